"""Learning: what the networks see, the networks, the replay buffer and the multi-agent update.

- :mod:`~.train_config`: the hyperparameters (``config/train.yaml``, presets);
- :mod:`~.layout`: the actors' and critics' inputs, the one place MAGCLA, MADDPG and DDPG differ;
- :mod:`~.networks`: per-agent MLPs stacked into one batched matmul per layer;
- :mod:`~.normalizer`: running mean / std normalizers;
- :mod:`~.replay`: the episode-major buffer, HER and SHER sampling;
- :mod:`~.learner`: :class:`~.learner.MultiAgentDDPG`, MAGCLA, MADDPG and DDPG as flags;
- :mod:`~.torch_settings`: the update's precision and threads on this machine;
- :mod:`~.faults`: fault-aware training (per-cycle fault draws, the open pose, the mask);
- :mod:`~.policy`: exported policies (safetensors + JSON, no pickle), loaded and run in numpy.

The loop that drives these is :mod:`magcla_ros.core.training`. Callers import each name from
its module; this package re-exports nothing.
"""
