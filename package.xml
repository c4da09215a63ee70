<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>magcla_ros</name>
  <version>0.1.0</version>
  <description>
    MAGCLA+SHER multi-agent in-hand manipulation on the Shadow hand: a ROS-free learning core
    (MuJoCo tasks, finger partition, batched MAGCLA/MADDPG/DDPG with SHER/HER) and a ROS 2 node
    graph with one process per finger agent, fault injection and MCAP recording.
  </description>
  <maintainer email="magcla@example.com">magcla_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- Python packages rosdep resolves (pip keys); requirements.txt pins the versions. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-mujoco-pip</exec_depend>
  <exec_depend>python3-torch-pip</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <!-- foxglove_node's foxglove-sdk has no rosdep key: requirements.txt installs it. -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
