"""Thin ROS 2 nodes over the core: parameters, message conversion, calls into the core."""
