"""magcla_ros: MAGCLA+SHER multi-agent in-hand manipulation as a ROS 2 package."""

__version__ = '0.1.0'
