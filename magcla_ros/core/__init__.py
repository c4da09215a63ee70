"""The ROS-free core: tasks, hand partition, networks, replay, training and evaluation.

Nothing in this package imports rclpy or any ROS message package (a test proves it), so it
runs and is tested without a ROS graph.
"""


def _drop_unrelated_import_notice() -> None:
    """Drop gymnasium-robotics' import-time notice about its Adroit envs.

    gymnasium-robotics 1.4.2 prints a reward-change notice for the Adroit tasks to stderr at
    import; the Shadow hand tasks used here are not affected, and the line would otherwise
    appear in every node's and every command's output.
    """
    try:
        from farama_notifications import notifications
    except ImportError:
        return
    notifications.pop('gymnasium_robotics', None)


_drop_unrelated_import_notice()
