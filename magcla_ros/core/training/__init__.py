"""Training: Algorithm 1 over a run folder, one job per module.

- :mod:`~.loop`: :func:`~.loop.train`, the loop as Algorithm 1, and the run it works on;
- :mod:`~.run_folder`: the folder's layout, run.json, progress.csv, checkpoints, resume checks;
- :mod:`~.collection`: exploring episodes (in line or on a background thread), validation;
- :mod:`~.recorded`: recorded episodes (bags) that fill the replay buffer first;
- :mod:`~.warm_start`: a new run from another run's checkpoint;
- :mod:`~.epoch_log`: progress.csv rows, TensorBoard, the progress bar, the profile timer;
- :mod:`~.workers`: torch.distributed workers and CPU thread pinning.

Callers import each name from its module; ``torchrun`` runs :mod:`magcla_ros.commands.train`.
"""
