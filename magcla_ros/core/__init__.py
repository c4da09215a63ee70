"""The ROS-free core, one sub-package per part of the method.

- :mod:`~.env`: the hand, its agents, the tasks, the simulators, the observation and its ticks;
- :mod:`~.learning`: what the networks see, the networks, replay (HER, SHER), the update;
- :mod:`~.training`: Algorithm 1 over a run folder (collection, checkpoints, resume);
- :mod:`~.evaluation`: the test set, the malfunction tests, Tables I and II, plots, motion;
- :mod:`~.files`: configuration, crash-safe files, checkpoints, run folders, shipped models;
- :mod:`~.viz`: the ROS-free halves of the Foxglove and RViz nodes (meshes, the relay);
- :mod:`~.render`: pictures and videos of the hand (offscreen OpenGL), only for the render
  commands and ``camera_node``.

Nothing in this package imports rclpy or any ROS message package, nor the CLI, the commands or
the nodes built on it (tests prove both), so it runs and is tested without a ROS graph. No
sub-package re-exports: callers import each name from its module.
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
