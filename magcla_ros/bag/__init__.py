"""MCAP bags in the ROS 2 profile that ``ros2 bag`` reads, written and read without rclpy.

- :mod:`.msgdefs`: the ``ros2msg`` schema text of a message type (the .msg file with its
  dependencies, as rosbag2 concatenates them) and its type hash;
- :mod:`.writer`: :class:`~.writer.BagWriter`, chunked, flushed periodically, finalized with
  rosbag2's metadata record;
- :mod:`.reader`: read a bag back, also one that was never finalized (its writer was killed).
"""
