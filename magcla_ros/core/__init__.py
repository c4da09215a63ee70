"""The ROS-free core: tasks, hand partition, networks, replay, training and evaluation.

Nothing in this package imports rclpy or any ROS message package (a test proves it), so it
runs and is tested without a ROS graph.
"""
