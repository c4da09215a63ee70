"""A cheap multi-agent goal task (no MuJoCo) with the batched API of ``BatchedHandEnv``.

A point in the plane must reach a goal. Three agents push it, each along its own fixed axis
(0, 120 and 240 degrees) through its own actuators (1, 2 and 3 of them, uneven as on the
hand): any single agent can only move the point along one line, so reaching a goal off those
lines needs at least two agents to cooperate, and stopping on it needs their pushes to cancel.
The reward is sparse (0 within ``DISTANCE_THRESHOLD`` of the goal, else -1) and episodes last
``EPISODE_STEPS`` steps, so a whole learning run takes a minute on two cores (the learning
test). ``task='toy'`` in the trainer selects it.

Observation (4): point position (2) and the last displacement (2). Achieved goal: the point
position; desired goal: the target position (2). Actions: 6 values in [-1, 1].

A disabled agent (malfunction tests, fault-aware training) holds its open pose
(:data:`OPEN_PUSH`): it goes on pushing at a fifth of its strength, as a finger held open still
presses on the object, so the other two must counteract it. An open pose of 0 would merely
remove the agent, which a policy trained on a healthy team already absorbs by feedback (any
two axes span the plane).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from magcla_ros.core.env.hand import build_partition, HandPartition

EPISODE_STEPS = 20
DISTANCE_THRESHOLD = 0.1
STEP_SIZE = 0.15
"""Displacement per step of one agent pushing at full strength along its axis."""
ARENA = 1.0
"""The point stays in [-ARENA, ARENA]^2."""
SPAWN = 0.8
"""Start points and goals are uniform in [-SPAWN, SPAWN]^2."""

OPEN_PUSH = 0.2
"""Normalized action every actuator of a disabled agent holds (its 'open pose')."""
TOY_HAND_CONFIG: dict[str, Any] = {
    'agents': {'a': ['A0'], 'b': ['B0', 'B1'], 'c': ['C0', 'C1', 'C2']},
    'neighbours': {'a': ['b'], 'b': ['a', 'c'], 'c': ['b']},
    'open_pose': {'default': OPEN_PUSH},
}
ACTUATOR_NAMES = ('A0', 'B0', 'B1', 'C0', 'C1', 'C2')
AGENT_ANGLES_DEG = {'a': 0.0, 'b': 120.0, 'c': 240.0}


def make_toy_partition() -> HandPartition:
    """Return the toy task's three agents, their actuators and a chain of neighbours a - b - c."""
    ctrl_range = np.tile([-1.0, 1.0], (len(ACTUATOR_NAMES), 1))
    return build_partition(ACTUATOR_NAMES, ctrl_range, TOY_HAND_CONFIG)


def _push_matrix(partition: HandPartition) -> np.ndarray:
    """(n_actuators, 2): an agent's actuators share its axis and split its full strength."""
    matrix = np.zeros((partition.n_actuators, 2))
    for agent, angle in AGENT_ANGLES_DEG.items():
        actuators = partition.actuators_of(agent)
        direction = np.array([np.cos(np.radians(angle)), np.sin(np.radians(angle))])
        matrix[actuators] = STEP_SIZE * direction / len(actuators)
    return matrix


def goal_distance(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Euclidean distance over the last axis."""
    return np.linalg.norm(np.asarray(achieved) - np.asarray(desired), axis=-1)


def compute_reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Sparse reward, vectorized over leading axes: 0 at the goal, -1 elsewhere (float32)."""
    return -(goal_distance(achieved, desired) > DISTANCE_THRESHOLD).astype(np.float32)


def is_success(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """1.0 where the point is within the threshold of the goal, else 0.0."""
    return (goal_distance(achieved, desired) <= DISTANCE_THRESHOLD).astype(np.float32)


class BatchedToyEnv:
    """``n_envs`` toy tasks stepped together; same call pattern as ``BatchedHandEnv``."""

    obs_dim = 4
    goal_dim = 2
    action_dim = len(ACTUATOR_NAMES)

    def __init__(self, n_envs: int, horizon: int = EPISODE_STEPS):
        self.n_envs = n_envs
        self.episode_steps = horizon
        self.partition = make_toy_partition()
        self._push = _push_matrix(self.partition)
        self._position = np.zeros((n_envs, 2))
        self._delta = np.zeros((n_envs, 2))
        self._goal = np.zeros((n_envs, 2))
        self._steps = np.zeros(n_envs, dtype=np.int64)

    def compute_reward(self, achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        """See :func:`compute_reward`."""
        return compute_reward(achieved, desired)

    def _observation(self) -> dict[str, np.ndarray]:
        return {
            'observation': np.concatenate([self._position, self._delta], 1).astype(np.float32),
            'achieved_goal': self._position.astype(np.float32),
            'desired_goal': self._goal.astype(np.float32),
        }

    def reset(self, seeds: Sequence[int | None] | None = None) -> dict[str, np.ndarray]:
        """Start every env: seed ``seeds[i]`` fixes env ``i``'s start point and goal."""
        seeds = list(seeds) if seeds is not None else [None] * self.n_envs
        if len(seeds) != self.n_envs:
            raise ValueError(f'expected {self.n_envs} seeds, got {len(seeds)}')
        for i, seed in enumerate(seeds):
            rng = np.random.default_rng(seed)
            self._position[i] = rng.uniform(-SPAWN, SPAWN, 2)
            self._goal[i] = rng.uniform(-SPAWN, SPAWN, 2)
        self._delta[:] = 0.0
        self._steps[:] = 0
        return self._observation()

    def step(self, actions: np.ndarray
             ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply ``actions`` (n_envs, 6) in [-1, 1] to every env.

        Returns obs, rewards, terminated, truncated and ``{'is_success': (n_envs,)}``; an
        episode ends (truncated) after ``episode_steps`` steps and needs a reset.
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.n_envs, self.action_dim) or not np.all(np.isfinite(actions)):
            raise ValueError(f'expected finite actions of shape {(self.n_envs, self.action_dim)}'
                             f', got {actions.shape}')
        previous = self._position.copy()
        self._position = np.clip(previous + np.clip(actions, -1, 1) @ self._push, -ARENA, ARENA)
        self._delta = self._position - previous
        self._steps += 1
        obs = self._observation()
        rewards = compute_reward(obs['achieved_goal'], obs['desired_goal'])
        terminated = np.zeros(self.n_envs, dtype=bool)
        truncated = self._steps >= self.episode_steps
        info = {'is_success': is_success(obs['achieved_goal'], obs['desired_goal'])}
        return obs, rewards, terminated, truncated, info

    def close(self) -> None:
        """Nothing to release (API parity with ``BatchedHandEnv``)."""
