"""The Shadow hand's partition into agents, the neighbour graph, and fault semantics.

One place defines which actuators each agent commands and whose actions its actor observes
(``config/hand.yaml``); the trainer, the evaluator and every node ask :class:`HandPartition`.

Actions are the normalized 20-vector of the gymnasium-robotics hand, in the model's actuator
order, each entry in [-1, 1] mapped linearly onto the actuator's ctrlrange.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from magcla_ros.core.files.config import ConfigError, load_yaml

AGENT_NAMES: tuple[str, ...] = ('wrist', 'thumb', 'index', 'middle', 'ring', 'little')
"""The six agents of the paper, in the order of ``config/hand.yaml``."""

SINGLE_AGENT = 'all'
"""Name of the one agent of the single-policy baseline (DDPG), which commands all actuators."""

ACTUATOR_PREFIX = 'robot0:'
NO_FAULT = 'none'


def strip_prefix(name: str) -> str:
    """Return an actuator or joint name without the model's ``robot0:`` prefix."""
    return name[len(ACTUATOR_PREFIX):] if name.startswith(ACTUATOR_PREFIX) else name


@dataclasses.dataclass(frozen=True, eq=False)
class HandPartition:
    """Which actuators each agent commands, whom it observes, and what 'open' means.

    Attributes:
        actuator_names: the model's actuator names without prefix, in model (action) order.
        agents: agent names in stacking order.
        agent_actuators: agent -> indices into the action vector, in config order.
        neighbours: agent -> the agents whose previous actions its actor observes.
        open_action: (n_actuators,) normalized action of the open pose (fault override).
    """

    actuator_names: tuple[str, ...]
    agents: tuple[str, ...]
    agent_actuators: Mapping[str, np.ndarray]
    neighbours: Mapping[str, tuple[str, ...]]
    open_action: np.ndarray

    @property
    def n_actuators(self) -> int:
        """Return the length of the full action vector (20 on the Shadow hand)."""
        return len(self.actuator_names)

    @property
    def n_agents(self) -> int:
        """Return the number of agents."""
        return len(self.agents)

    def action_size(self, agent: str) -> int:
        """Return the number of actuators agent ``agent`` commands."""
        return len(self.actuators_of(agent))

    def actuators_of(self, agent: str) -> np.ndarray:
        """Return the action-vector indices of the actuators ``agent`` commands."""
        self.check_agent(agent)
        return self.agent_actuators[agent]

    def actuator_names_of(self, agent: str) -> tuple[str, ...]:
        """Actuator names (without prefix) commanded by ``agent``, in its own order."""
        return tuple(self.actuator_names[i] for i in self.actuators_of(agent))

    def check_agent(self, agent: str) -> None:
        """Raise ``ValueError`` naming the known agents if ``agent`` is not one of them."""
        if agent not in self.agent_actuators:
            raise ValueError(
                f'unknown finger/agent {agent!r}; known: {", ".join(self.agents)}')

    def observed_agents(self, agent: str, with_neighbours: bool = True) -> tuple[str, ...]:
        """Return the agents whose previous actions ``agent``'s actor sees: itself, neighbours."""
        self.check_agent(agent)
        if not with_neighbours:
            return (agent,)
        return (agent, *self.neighbours.get(agent, ()))

    def observed_actuators(self, agent: str, with_neighbours: bool = True) -> np.ndarray:
        """Return the sorted action indices whose previous values ``agent``'s actor observes."""
        indices = [self.actuators_of(a) for a in self.observed_agents(agent, with_neighbours)]
        return np.sort(np.concatenate(indices))

    def parse_faults(self, spec: str | Iterable[str]) -> frozenset[str]:
        """Parse a fault set: ``'none'``/``''``, one agent name, or a comma-separated list.

        Names are case-insensitive and surrounding blanks are ignored; duplicates collapse.
        Raises ``ValueError`` naming the unknown entries, so a typo never clears a fault.
        """
        if isinstance(spec, str):
            items = [s.strip().lower() for s in spec.split(',')]
        else:
            items = [str(s).strip().lower() for s in spec]
        items = [s for s in items if s]
        if not items or items == [NO_FAULT]:
            return frozenset()
        unknown = sorted({s for s in items if s not in self.agent_actuators})
        if unknown:
            known = ', '.join(self.agents)
            raise ValueError(
                f'unknown finger(s) {", ".join(unknown)} in fault {spec!r}; '
                f'use {NO_FAULT!r} or names from: {known}')
        return frozenset(items)

    def fault_mask(self, faults: Iterable[str]) -> np.ndarray:
        """Return the boolean (n_actuators,) mask of the actuators overridden by ``faults``."""
        mask = np.zeros(self.n_actuators, dtype=bool)
        for agent in faults:
            mask[self.actuators_of(agent)] = True
        return mask

    def apply_faults(self, actions: np.ndarray, faults: Iterable[str]) -> np.ndarray:
        """Return a copy of ``actions`` (..., n_actuators) with faulty agents set to open.

        The result is what the hand executes and what neighbours and critics observe.
        """
        actions = np.asarray(actions)
        if actions.shape[-1] != self.n_actuators:
            raise ValueError(
                f'expected actions with {self.n_actuators} entries in the last axis, '
                f'got shape {actions.shape}')
        mask = self.fault_mask(faults)
        out = np.array(actions, copy=True)
        if mask.any():
            out[..., mask] = self.open_action[mask]
        return out

    def single_agent(self) -> HandPartition:
        """Return the single-policy view: one agent ``'all'`` commanding every actuator.

        Used by the DDPG baseline; fault semantics keep using the finger partition.
        """
        return dataclasses.replace(
            self,
            agents=(SINGLE_AGENT,),
            agent_actuators={SINGLE_AGENT: np.arange(self.n_actuators)},
            neighbours={SINGLE_AGENT: ()},
        )


def open_action_from_ctrlrange(ctrl_range: np.ndarray, open_pose: Sequence[float]) -> np.ndarray:
    """Return the normalized action of position targets ``open_pose`` clipped to ``ctrl_range``."""
    ctrl_range = np.asarray(ctrl_range, dtype=np.float64)
    low, high = ctrl_range[:, 0], ctrl_range[:, 1]
    target = np.clip(np.asarray(open_pose, dtype=np.float64), low, high)
    center, half_range = (high + low) / 2.0, (high - low) / 2.0
    return np.clip((target - center) / half_range, -1.0, 1.0)


def build_partition(
    actuator_names: Sequence[str],
    ctrl_range: np.ndarray,
    hand_config: Mapping[str, Any] | None = None,
) -> HandPartition:
    """Build the partition from the model's actuator names and ctrlrange and ``hand.yaml``.

    Raises ``ConfigError`` naming the key if the config's agents are not a disjoint cover of
    the model's actuators, or if a neighbour is not an agent.
    """
    config = dict(hand_config) if hand_config is not None else load_yaml('hand.yaml')
    names = tuple(strip_prefix(n) for n in actuator_names)
    index_of = {n: i for i, n in enumerate(names)}
    agents_cfg = config.get('agents')
    if not isinstance(agents_cfg, dict) or not agents_cfg:
        raise ConfigError('hand.yaml: agents: expected a mapping of agent -> actuator names')
    agent_actuators: dict[str, np.ndarray] = {}
    owner: dict[str, str] = {}
    for agent, actuators in agents_cfg.items():
        if not isinstance(actuators, list) or not actuators:
            raise ConfigError(f'hand.yaml: agents.{agent}: expected a list of actuator names')
        indices = []
        for actuator in actuators:
            name = strip_prefix(str(actuator))
            if name not in index_of:
                raise ConfigError(
                    f'hand.yaml: agents.{agent}: actuator {name!r} is not in the model '
                    f'(model actuators: {", ".join(names)})')
            if name in owner:
                raise ConfigError(
                    f'hand.yaml: agents.{agent}: actuator {name!r} already belongs to '
                    f'{owner[name]!r}; agents must be disjoint')
            owner[name] = agent
            indices.append(index_of[name])
        agent_actuators[str(agent)] = np.asarray(indices, dtype=np.int64)
    missing = [n for n in names if n not in owner]
    if missing:
        raise ConfigError(f'hand.yaml: agents: actuators {missing} belong to no agent')
    agents = tuple(agent_actuators)
    neighbours_cfg = config.get('neighbours') or {}
    if not isinstance(neighbours_cfg, dict):
        raise ConfigError('hand.yaml: neighbours: expected a mapping of agent -> agent list')
    neighbours: dict[str, tuple[str, ...]] = {}
    for agent in agents:
        listed = neighbours_cfg.get(agent) or []
        if not isinstance(listed, list):
            raise ConfigError(f'hand.yaml: neighbours.{agent}: expected a list of agents')
        for other in listed:
            if other not in agent_actuators or other == agent:
                raise ConfigError(
                    f'hand.yaml: neighbours.{agent}: {other!r} is not another agent '
                    f'(agents: {", ".join(agents)})')
        neighbours[agent] = tuple(listed)
    unknown = sorted(set(neighbours_cfg) - set(agents))
    if unknown:
        raise ConfigError(f'hand.yaml: neighbours: unknown agent(s) {unknown}')
    open_cfg = config.get('open_pose') or {}
    if not isinstance(open_cfg, dict):
        raise ConfigError('hand.yaml: open_pose: expected a mapping')
    try:
        default = float(open_cfg.get('default', 0.0))
        open_pose = [float(open_cfg.get(n, default)) for n in names]
    except (TypeError, ValueError) as error:
        raise ConfigError(f'hand.yaml: open_pose: {error}') from error
    unknown = sorted(set(open_cfg) - set(names) - {'default'})
    if unknown:
        raise ConfigError(f'hand.yaml: open_pose: unknown actuator(s) {unknown}')
    open_action = open_action_from_ctrlrange(ctrl_range, open_pose)
    open_action.setflags(write=False)
    return HandPartition(names, agents, agent_actuators, neighbours, open_action)


def partition_from_model(model: Any, hand_config: Mapping[str, Any] | None = None
                         ) -> HandPartition:
    """Build the partition of a ``mujoco.MjModel`` (its actuator names and ctrlrange)."""
    import mujoco  # local: hand.py stays importable without MuJoCo for pure config checks

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(model.nu)]
    return build_partition(names, np.array(model.actuator_ctrlrange), hand_config)
