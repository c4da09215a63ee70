"""What each network is fed: the one place where MAGCLA, MADDPG and DDPG differ.

All three algorithms run the same stacked networks (``networks.py``) and the same update
(``learner.py``); :class:`ObservationLayout` decides the inputs:

- MAGCLA: agent *i*'s actor sees ``[obs, goal, previous actions of i and its neighbours]``.
  In the stacked actor the previous actions are the full action vector multiplied by
  ``prev_action_mask[i]``, so every actor has the same input width; an exported actor keeps only
  the columns :meth:`ObservationLayout.observed_actuators` lists.
- MADDPG: the actors see ``[obs, goal]`` only (no previous-action columns at all).
- DDPG: one agent ``'all'`` (``HandPartition.single_agent()``) commands every actuator and its
  actor sees ``[obs, goal]``.

With ``fault_input`` (a training-config flag, off by default) every actor's input ends with the
*disabled mask*: one column per agent of ``fault_agents``, 1.0 where that agent is held open by
a fault at that step (as ``/fault`` tells the graph), 0.0 otherwise. The mask is not normalized
and every actor sees all of it, its own agent's column included.
:meth:`ObservationLayout.actor_input_parts` gives the order of the pieces.

Every critic sees the global ``[obs, goal, all actions]``. Agents command uneven numbers of
actuators (2/5/3/3/3/4 on the hand), so actor outputs are padded to ``max_action_size``;
``action_index`` / ``action_valid`` map padded outputs onto the action vector.
"""
from __future__ import annotations

from typing import Any, TypeVar

import numpy as np

from magcla_ros.core.env.hand import HandPartition

ALGOS_OBSERVING_ACTIONS = ('magcla',)
Array = TypeVar('Array')   # a numpy array or a torch tensor: actor_input_parts orders either


class ObservationLayout:
    """Actor and critic inputs and the action padding for one algorithm on one partition.

    Attributes:
        partition: the partition the agents follow (the single-agent view for 'ddpg').
        algo: 'magcla', 'maddpg' or 'ddpg'.
        agents: agent names in stacking order; ``n_agents`` of them.
        n_actuators: length of the full action vector.
        obs_dim, goal_dim: widths of the raw observation and goal.
        action_sizes: actuators per agent; ``max_action_size`` is their maximum.
        observes_actions: whether actors see previous actions (MAGCLA only).
        fault_input: whether actors see the disabled mask.
        n_fault_columns: its width: ``len(fault_agents)`` with ``fault_input``, else 0.
        actor_input_dim: obs_dim + goal_dim (+ n_actuators for MAGCLA) + n_fault_columns.
        critic_input_dim: obs_dim + goal_dim + n_actuators.
        prev_action_mask: (n_agents, n_actuators) float32, 1 where the actor sees that
            previous action (all zeros unless MAGCLA).
        own_action_mask: (n_agents, n_actuators) float32, 1 where the agent commands it.
        action_index: (n_agents, max_action_size) int64, padded output slot -> action index
            (0 in padding slots).
        action_valid: (n_agents, max_action_size) bool, False in padding slots.
        owner_agent, owner_slot: (n_actuators,) int64, for each action index the agent that
            commands it and that agent's output slot.
        fault_agents: the agents a fault disables and a replay ``disabled`` mask lists: the
            agents of the partition given (the fingers, also under DDPG's single agent).
        fault_owner: (n_actuators,) int64, for each action index its agent in ``fault_agents``.
        open_action: (n_actuators,) the open pose a disabled agent's actuators hold.
    """

    def __init__(self, partition: HandPartition, algo: str, obs_dim: int, goal_dim: int,
                 fault_input: bool = False):
        if algo not in ('magcla', 'maddpg', 'ddpg'):
            raise ValueError(f"algo: {algo!r} is not one of ['magcla', 'maddpg', 'ddpg']")
        # What with_fault_input rebuilds from (DDPG replaces the partition below).
        self._arguments = (partition, algo, obs_dim, goal_dim)
        self.fault_agents: tuple[str, ...] = tuple(partition.agents)
        self.fault_owner = np.zeros(partition.n_actuators, dtype=np.int64)
        for k, agent in enumerate(self.fault_agents):
            self.fault_owner[partition.actuators_of(agent)] = k
        self.open_action = np.asarray(partition.open_action)
        if algo == 'ddpg' and partition.n_agents > 1:
            partition = partition.single_agent()
        self.partition = partition
        self.algo = algo
        self.agents: tuple[str, ...] = tuple(partition.agents)
        self.n_agents = len(self.agents)
        self.n_actuators = partition.n_actuators
        self.obs_dim = int(obs_dim)
        self.goal_dim = int(goal_dim)
        self.action_sizes: tuple[int, ...] = tuple(partition.action_size(a) for a in self.agents)
        self.max_action_size = max(self.action_sizes)
        self.observes_actions = algo in ALGOS_OBSERVING_ACTIONS
        self.fault_input = bool(fault_input)
        self.n_fault_columns = len(self.fault_agents) if self.fault_input else 0
        self._fault_column_start = (self.obs_dim + self.goal_dim
                                    + (self.n_actuators if self.observes_actions else 0))
        self.actor_input_dim = self._fault_column_start + self.n_fault_columns
        self.critic_input_dim = self.obs_dim + self.goal_dim + self.n_actuators

        self.prev_action_mask = np.zeros((self.n_agents, self.n_actuators), dtype=np.float32)
        self.own_action_mask = np.zeros((self.n_agents, self.n_actuators), dtype=np.float32)
        self.action_index = np.zeros((self.n_agents, self.max_action_size), dtype=np.int64)
        self.action_valid = np.zeros((self.n_agents, self.max_action_size), dtype=bool)
        self.owner_agent = np.zeros(self.n_actuators, dtype=np.int64)
        self.owner_slot = np.zeros(self.n_actuators, dtype=np.int64)
        for i, agent in enumerate(self.agents):
            own = partition.actuators_of(agent)
            self.own_action_mask[i, own] = 1.0
            self.prev_action_mask[i, self.observed_actuators(agent)] = 1.0
            self.action_index[i, :len(own)] = own
            self.action_valid[i, :len(own)] = True
            self.owner_agent[own] = i
            self.owner_slot[own] = np.arange(len(own))
        for array in (self.prev_action_mask, self.own_action_mask, self.action_index,
                      self.action_valid, self.owner_agent, self.owner_slot, self.fault_owner):
            array.setflags(write=False)

    def with_fault_input(self, fault_input: bool) -> ObservationLayout:
        """Return this layout with ``fault_input`` set as given (the same one if it is)."""
        if bool(fault_input) == self.fault_input:
            return self
        return ObservationLayout(*self._arguments, fault_input=fault_input)

    def actor_input_parts(self, obs_goal: Array, observed_prev: Array, disabled: Array
                          ) -> list[Array]:
        """Return the pieces of an actor input in their order, for the caller to concatenate.

        ``obs_goal``: the normalized obs and goal; ``observed_prev``: the previous actions the
        actor sees (the stacked actor: the full vector times ``prev_action_mask``; an exported
        one: the observed columns); ``disabled``: the float disabled mask over
        ``fault_agents``. A piece the layout has no columns for is left out. numpy arrays or
        torch tensors alike: the one place that orders the actor input.
        """
        parts = [obs_goal]
        if self.observes_actions:
            parts.append(observed_prev)
        if self.fault_input:
            parts.append(disabled)
        return parts

    def agent_index(self, agent: str) -> int:
        """Stacking index of ``agent``; ``ValueError`` naming the known agents otherwise."""
        self.partition.check_agent(agent)
        return self.agents.index(agent)

    def observed_actuators(self, agent: str) -> np.ndarray:
        """Sorted action indices whose previous values ``agent``'s actor observes.

        Empty unless MAGCLA; then the agent's own actuators and its neighbours'.
        """
        if not self.observes_actions:
            self.partition.check_agent(agent)
            return np.zeros(0, dtype=np.int64)
        return self.partition.observed_actuators(agent)

    def agent_actor_input_columns(self, agent: str) -> np.ndarray:
        """Columns of the stacked actor input that ``agent``'s actor really observes.

        ``obs`` (obs_dim), ``goal`` (goal_dim), the observed previous actions in index
        order, then with ``fault_input`` the whole disabled mask: the input of an exported
        per-agent actor.
        """
        base = np.arange(self.obs_dim + self.goal_dim)
        return np.concatenate([base, self.obs_dim + self.goal_dim
                               + self.observed_actuators(agent),
                               self._fault_column_start + np.arange(self.n_fault_columns)]
                              ).astype(np.int64)

    def manifest(self) -> dict[str, Any]:
        """JSON-ready description of the layout, stored next to exported policies."""
        agents = {}
        for agent, size in zip(self.agents, self.action_sizes):
            agents[agent] = {
                'actuators': self.partition.actuators_of(agent).tolist(),
                'actuator_names': list(self.partition.actuator_names_of(agent)),
                'observed_actuators': self.observed_actuators(agent).tolist(),
                'action_size': size,
                'actor_input_dim': int(len(self.agent_actor_input_columns(agent))),
            }
        manifest: dict[str, Any] = {
            'algo': self.algo,
            'agents': agents,
            'agent_order': list(self.agents),
            'n_actuators': self.n_actuators,
            'actuator_names': list(self.partition.actuator_names),
            'obs_dim': self.obs_dim,
            'goal_dim': self.goal_dim,
            'actor_input': 'normalized obs, normalized goal, observed previous actions',
        }
        if self.fault_input:
            # Only then: the layout of a run without the mask reads as it did before it
            # existed (run.json layouts are compared by warm starts).
            manifest['actor_input'] += ', disabled mask of fault_agents'
            manifest['fault_input'] = True
            manifest['fault_agents'] = list(self.fault_agents)
        return manifest
