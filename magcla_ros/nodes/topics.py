"""Every topic and service name of the graph and its QoS profile: the one place that says them.

The nodes, the recorder, the launcher, the tests and ``docs/graph.md`` all use these names, so a
renamed topic is renamed everywhere. QoS, in short (``docs/graph.md`` explains the why):

- the simulator's per-step outputs (state, effective actions, status) are reliable and
  *transient local* with a short history, so a late-joining or restarted agent gets the latest
  step at once and can rejoin;
- the agents' commands are reliable and volatile: an old command is never replayed;
- the fault set is latched (reliable, transient local, depth 1), the ``/fault`` input is
  reliable and volatile so that any publisher (volatile or transient local) matches it;
- ``/clock`` is reliable with depth 1 (matches rclpy's best-effort clock subscription too).
"""
from __future__ import annotations

from typing import Sequence

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# ---------------------------------------------------------------- topics

CLOCK = '/clock'
"""rosgraph_msgs/Clock: simulated time, ``tick * 0.04 s`` (core.env.observation's ticks)."""
JOINT_STATES = '/hand/joint_states'
"""sensor_msgs/JointState: the 24 robot joints' positions and velocities (obs[0:48])."""
OBJECT_ODOM = '/object/odom'
"""nav_msgs/Odometry: the object's pose (obs[54:61]) and velocity (obs[48:54])."""
GOAL_POSE = '/object/goal_pose'
"""geometry_msgs/PoseStamped: the desired object pose of the episode (the goal, 7)."""
EPISODE_STATUS = '/episode/status'
"""diagnostic_msgs/DiagnosticArray: one status 'episode' with step, success, faults, ..."""
MARKERS = '/hand/markers'
"""visualization_msgs/MarkerArray: hand bodies, links, object and goal for Foxglove/RViz."""
IMAGE = '/hand/image'
"""sensor_msgs/CompressedImage: camera_node's picture of the hand (``magcla launch --camera``)."""
DIAGNOSTICS = '/diagnostics'
"""diagnostic_msgs/DiagnosticArray: one status per agent (OK / STALE) and one for the sim."""
FAULT_INPUT = '/fault'
"""std_msgs/String: a finger, a comma list or 'none' (what ``magcla fault`` publishes)."""
FAULT_STATE = '/faults/active'
"""diagnostic_msgs/DiagnosticStatus (latched): the requested fault set and the schedule."""


EFFECTIVE = '/agents/effective'
"""sensor_msgs/JointState: what the simulator executed for all actuators (``inputs:=topics``)."""
OBSERVATION = '/agents/observation'
RECORDER_PROGRESS = '/recorder/progress'
"""rosgraph_msgs/Clock: the stamp of the newest ``/episode/status`` the recorder has written."""
"""std_msgs/Float64MultiArray: tick, state, goal and previous actions: all an agent reads."""


def command_topic(agent: str) -> str:
    """sensor_msgs/JointState an agent publishes: its actuators' normalized actions."""
    return f'/agents/{agent}/command'


def effective_topic(agent: str) -> str:
    """sensor_msgs/JointState the simulator publishes: what it executed for ``agent``."""
    return f'/agents/{agent}/effective'


# ---------------------------------------------------------------- services

RESET_SERVICE = '/sim/reset'
"""std_srvs/Trigger: end the current episode now and start the next one."""
PAUSE_SERVICE = '/sim/pause'
"""std_srvs/SetBool: true pauses stepping, false resumes."""
STEP_SERVICE = '/sim/step'
"""std_srvs/Trigger: while paused, run exactly one step."""

# ---------------------------------------------------------------- QoS profiles

STEP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""The simulator's per-step outputs: state, goal, effective actions, status, markers.

Depth 100: a reliable writer drops what a slow reader (the recorder under load) has not taken
from its last ``depth`` samples; 100 steps is 0.7 s of slack at 150 steps/s.
"""

COMMAND_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
"""The agents' commands; also ``/diagnostics`` (as diagnostic_updater publishes it)."""

CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
"""``/clock``."""

LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""The fault set: late joiners (the simulator, the recorder) get the current value."""

IMAGE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=5,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
"""``/hand/image``: reliable, so the recorder's reliable reader matches; a few frames deep."""

FAULT_INPUT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
"""``/fault`` subscription: volatile, so it matches volatile and transient local publishers."""


def graph_topics(command_agents: Sequence[str], fingers: Sequence[str]
                 ) -> dict[str, tuple[str, QoSProfile]]:
    """Topic -> (type name, QoS) of every topic the graph publishes.

    ``command_agents`` are the agents that publish commands (the six fingers, or ``all``),
    ``fingers`` the partition's agents (one effective-action topic each). The recorder
    subscribes to these at start-up, before discovery would find them, so the first steps are
    in the bag.
    """
    graph: dict[str, tuple[str, QoSProfile]] = {
        CLOCK: ('rosgraph_msgs/msg/Clock', CLOCK_QOS),
        JOINT_STATES: ('sensor_msgs/msg/JointState', STEP_QOS),
        OBJECT_ODOM: ('nav_msgs/msg/Odometry', STEP_QOS),
        GOAL_POSE: ('geometry_msgs/msg/PoseStamped', STEP_QOS),
        EPISODE_STATUS: ('diagnostic_msgs/msg/DiagnosticArray', STEP_QOS),
        MARKERS: ('visualization_msgs/msg/MarkerArray', STEP_QOS),
        IMAGE: ('sensor_msgs/msg/CompressedImage', IMAGE_QOS),
        DIAGNOSTICS: ('diagnostic_msgs/msg/DiagnosticArray', COMMAND_QOS),
        FAULT_INPUT: ('std_msgs/msg/String', FAULT_INPUT_QOS),
        FAULT_STATE: ('diagnostic_msgs/msg/DiagnosticStatus', LATCHED_QOS),
    }
    graph[EFFECTIVE] = ('sensor_msgs/msg/JointState', STEP_QOS)
    graph[OBSERVATION] = ('std_msgs/msg/Float64MultiArray', STEP_QOS)
    for agent in command_agents:
        graph[command_topic(agent)] = ('sensor_msgs/msg/JointState', COMMAND_QOS)
    for finger in fingers:
        graph[effective_topic(finger)] = ('sensor_msgs/msg/JointState', STEP_QOS)
    return graph
