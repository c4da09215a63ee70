"""Fault-aware training: which agent breaks in which training episode, and from which step.

With ``train_faults`` P > 0 every exploration episode, with probability P, has one agent drawn
at random from the candidates (``train_fault_agents``: the fingers, every agent but the wrist,
by default) disabled from a random step to the end of the episode. The semantics are those of
the evaluator's malfunction tests and of ``/fault`` in the graph: from that step on the agent's
actuators are commanded to the open pose by :meth:`HandPartition.apply_faults` (the one
implementation of the override); the overridden action is what the env executes, what the
replay stores and what every actor sees as the previous action on the next step.

The draws of one cycle come from their own stream, ``SeedSequence((seed, rank, epoch, cycle,
FAULT_STREAM))``, as the cycle's env seeds come from ``(seed, rank, epoch, cycle)``
(:func:`~magcla_ros.core.evaluation.evaluate.training_seeds`): they never touch the exploration or
sampling generators, a run without faults draws nothing, and a resumed run draws the same
faults without any state to save. Per episode three numbers are drawn whatever their values
(faulted or not, which agent, from which step), so the schedule of one episode never depends
on another's.

The schedule of every faulted training episode is written to ``faults.csv`` in the run folder
(:data:`FAULTS_CSV_FIELDS`).
"""
from __future__ import annotations

import dataclasses
import re
from typing import Any, Iterable, Sequence

import numpy as np

from magcla_ros.core.env.hand import HandPartition
from magcla_ros.core.evaluation.evaluate import EXCLUDED_FROM_AVERAGE
from magcla_ros.core.files.run_files import FAULTS_FILE  # noqa: F401 (re-exported)

FAULT_STREAM = 13
"""Last entry of the per-cycle SeedSequence of the fault draws (its own stream)."""
FINGERS = 'fingers'
"""``train_fault_agents`` value: every agent but the wrist (the paper's finger malfunctions)."""
ALL_AGENTS = 'all'
"""``train_fault_agents`` value: every agent, the wrist included."""
FAULTS_CSV_FIELDS = ('epoch', 'cycle', 'rank', 'episode', 'env_seed', 'agent', 'from_step')
"""One row per faulted episode: epoch and cycle (0-based, the epoch as the trainer counts its
loop), worker, episode index in the cycle, its env seed, the disabled agent and its first
disabled step."""
_AGENT_LIST = re.compile(r'^\s*[A-Za-z0-9_]+\s*(,\s*[A-Za-z0-9_]+\s*)*$')


def check_fault_agents_spec(spec: str) -> None:
    """Raise ``ValueError`` unless ``spec`` is 'fingers', 'all' or a comma list of names.

    Whether the names are agents of the task is checked by :func:`fault_candidates`, which
    knows the partition.
    """
    if not isinstance(spec, str) or not _AGENT_LIST.match(spec):
        raise ValueError(f'expected {FINGERS!r}, {ALL_AGENTS!r} or a comma list of agents '
                         f'(thumb,index), got {spec!r}')


def fault_candidates(spec: str, partition: HandPartition) -> tuple[str, ...]:
    """Return the agents a training fault is drawn from, in partition order.

    ``spec``: 'fingers' (every agent but the wrist), 'all', or a comma list of agent names
    (``ValueError`` naming an unknown one, as ``/fault`` does).
    """
    check_fault_agents_spec(spec)
    name = spec.strip().lower()
    if name == FINGERS:
        chosen = [a for a in partition.agents if a not in EXCLUDED_FROM_AVERAGE]
    elif name == ALL_AGENTS:
        chosen = list(partition.agents)
    else:
        listed = partition.parse_faults(name)
        chosen = [a for a in partition.agents if a in listed]
    if not chosen:
        raise ValueError(f'{spec!r} leaves no agent to disable')
    return tuple(chosen)


@dataclasses.dataclass(frozen=True)
class EpisodeFaults:
    """The fault schedule of the ``n`` episodes of one cycle.

    Attributes:
        agents: per episode the disabled agent, or None for a healthy episode.
        from_steps: (n,) int64, the first disabled step of each faulted episode (the agent
            stays disabled to the end); ``horizon`` for a healthy one.
        horizon: steps per episode.
    """

    agents: tuple[str | None, ...]
    from_steps: np.ndarray
    horizon: int

    @property
    def n_episodes(self) -> int:
        """Number of episodes."""
        return len(self.agents)

    def faults_at(self, episode: int, step: int) -> frozenset[str]:
        """Return the fault set of ``episode`` at ``step`` (empty or one agent)."""
        agent = self.agents[episode]
        if agent is None or step < self.from_steps[episode]:
            return frozenset()
        return frozenset((agent,))

    def executed(self, partition: HandPartition, actions: np.ndarray, step: int) -> np.ndarray:
        """Return what the envs execute at ``step``: ``actions`` (n, A) with faults applied.

        A disabled agent's actuators hold the open pose (``partition.apply_faults``), in the
        dtype of ``actions``, as the evaluator's ``run_trial`` executes them.
        """
        actions = np.asarray(actions)
        if actions.shape[0] != self.n_episodes:
            raise ValueError(f'{actions.shape[0]} actions for {self.n_episodes} episodes')
        out = np.array(actions, copy=True)
        for episode in range(self.n_episodes):
            faults = self.faults_at(episode, step)
            if faults:
                out[episode] = partition.apply_faults(actions[episode], faults)
        return out

    def disabled(self, agents: Sequence[str]) -> np.ndarray:
        """Return the (n, T, len(agents)) bool mask: agent disabled at step t of episode e."""
        mask = np.zeros((self.n_episodes, self.horizon, len(agents)), dtype=bool)
        for episode, agent in enumerate(self.agents):
            if agent is not None:
                mask[episode, self.from_steps[episode]:, list(agents).index(agent)] = True
        return mask

    def rows(self, epoch: int, cycle: int, rank: int, seeds: Sequence[int]
             ) -> list[dict[str, Any]]:
        """Return the ``faults.csv`` rows of the faulted episodes (healthy ones give none)."""
        return [{'epoch': epoch, 'cycle': cycle, 'rank': rank, 'episode': episode,
                 'env_seed': int(seeds[episode]), 'agent': agent,
                 'from_step': int(self.from_steps[episode])}
                for episode, agent in enumerate(self.agents) if agent is not None]


def draw_episode_faults(rng: np.random.Generator, n_episodes: int, horizon: int, rate: float,
                        candidates: Sequence[str], last_start: int | None = None
                        ) -> EpisodeFaults:
    """Draw the faults of ``n_episodes`` episodes of ``horizon`` steps.

    Each episode is faulted with probability ``rate``; its agent is uniform over
    ``candidates`` and its first disabled step uniform in ``[0, horizon)``, or in
    ``[0, last_start]`` if given (0: from the first step, as the paper's malfunction test).
    """
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f'fault rate must lie in [0, 1], got {rate}')
    if last_start is not None and not 0 <= last_start < horizon:
        raise ValueError(f'last fault start must lie in [0, {horizon - 1}], got {last_start}')
    if not candidates:
        raise ValueError('no candidate agents to disable')
    faulted = rng.random(n_episodes) < rate
    which = rng.integers(0, len(candidates), n_episodes)
    from_steps = rng.integers(0, horizon if last_start is None else last_start + 1, n_episodes)
    agents = tuple(candidates[k] if f else None for f, k in zip(faulted, which))
    return EpisodeFaults(agents, np.where(faulted, from_steps, horizon).astype(np.int64),
                         horizon)


def training_faults(seed: int, rank: int, epoch: int, cycle: int, n_episodes: int,
                    horizon: int, rate: float, candidates: Sequence[str],
                    last_start: int | None = None) -> EpisodeFaults:
    """Return the faults of one cycle's training episodes on one worker (module docstring)."""
    rng = np.random.default_rng(np.random.SeedSequence((seed, rank, epoch, cycle,
                                                        FAULT_STREAM)))
    return draw_episode_faults(rng, n_episodes, horizon, rate, candidates, last_start)


def disabled_from_fault_sets(fault_sets: Iterable[Iterable[str]], agents: Sequence[str]
                             ) -> np.ndarray:
    """Return the (T, len(agents)) bool mask of per-step fault sets (a recorded timeline)."""
    rows = [[agent in set(faults) for agent in agents] for faults in fault_sets]
    return np.array(rows, dtype=bool).reshape(len(rows), len(agents))
