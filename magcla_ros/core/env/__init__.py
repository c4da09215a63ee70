"""The environment: the Shadow hand, its agents, the tasks and the simulators that step them.

- :mod:`~.hand`: the hand's partition into agents, the neighbour graph, the fault override;
- :mod:`~.tasks`: the task table (block, egg, egg-xyz), the gymnasium-robotics reference env,
  ``load_hand_model``;
- :mod:`~.observation`: the observation's size and names (joints in observation order) and the
  tick every step is stamped with; light (no gymnasium), for the nodes and the bag readers;
- :mod:`~.hand_env`: :class:`~.hand_env.HandEnv`, one env on MuJoCo, bit for bit the reference;
- :mod:`~.batched_env`: N envs stepped together (thread backend);
- :mod:`~.env_workers`: its process backend (worker processes, shared memory);
- :mod:`~.toy_task`: a cheap multi-agent goal task (no MuJoCo) for tests;
- :mod:`~.posed_hand`: the model put in a published state, which agents touch the object;
- :mod:`~.fault_schedule`: ``30:thumb;60:none`` schedules, which fingers are off at a step.

Callers import each name from its module; this package re-exports nothing.
"""
