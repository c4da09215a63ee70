"""Episodes as states to draw: recorded from the evaluator's run, with each step's caption.

An :class:`EpisodeStates` is what every video is made of, whether it comes from a live run
(:func:`live_episodes`, the evaluator's episodes of a seed under a :class:`FaultPlan`) or from a
bag (``magcla bag render``).
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Sequence

import numpy as np

from magcla_ros.core.env.hand import AGENT_NAMES, NO_FAULT
from magcla_ros.core.env.hand_env import GOAL_DIM, goal_distance
from magcla_ros.core.render.scene import HandScene, JOINT_POSITIONS, OBJECT_POSE


@dataclasses.dataclass(frozen=True)
class StepInfo:
    """What a frame's caption says about its step."""

    step: int
    rotation_error: float
    """rad between the object's and the goal's rotation."""
    success: bool
    faults: tuple[str, ...]
    """Fingers disabled at this step, in the partition's order."""


@dataclasses.dataclass
class EpisodeStates:
    """The states of one episode, the input of every video: what the graph publishes per step.

    Attributes:
        joint_positions: (T, 24) robot joint positions.
        object_poses: (T, 7) object position and quaternion (w, x, y, z).
        goal_poses: (T, 7) the goal of each step.
        faults: per state, the fingers disabled at its step.
        successes: per state, whether the goal is reached.
        title: what the panel is (a seed, a fault plan, a bag episode).
        seed: the env seed of the episode, if known.
    """

    joint_positions: np.ndarray
    object_poses: np.ndarray
    goal_poses: np.ndarray
    faults: list[tuple[str, ...]]
    successes: list[bool]
    title: str = ''
    seed: int | None = None

    def __post_init__(self) -> None:
        """Check that every per-step field has one entry per state."""
        n = len(self.joint_positions)
        lengths = {len(self.object_poses), len(self.goal_poses), len(self.faults),
                   len(self.successes)}
        if lengths != {n} or n == 0:
            raise ValueError(f'an episode needs the same number (> 0) of joint positions, '
                             f'object poses, goals, fault sets and successes; got {n} and '
                             f'{sorted(lengths)}')

    def __len__(self) -> int:
        """Return the number of states."""
        return len(self.joint_positions)

    @classmethod
    def from_observations(cls, observations: np.ndarray, goals: np.ndarray,
                          faults: Sequence[tuple[str, ...]], successes: Sequence[bool],
                          title: str = '', seed: int | None = None) -> EpisodeStates:
        """States of (T, 61) observations with their (T, 7) or (7,) goals."""
        observations = np.asarray(observations, dtype=np.float64)
        goals = np.broadcast_to(np.asarray(goals, dtype=np.float64),
                                (len(observations), GOAL_DIM))
        return cls(observations[:, JOINT_POSITIONS].copy(), observations[:, OBJECT_POSE].copy(),
                   goals.copy(), [tuple(f) for f in faults], [bool(s) for s in successes],
                   title, seed)

    @classmethod
    def from_record(cls, record: Any, title: str) -> EpisodeStates:
        """States of one whole episode of a bag, as the recorder wrote them.

        ``record`` is a :class:`~magcla_ros.bag.records.EpisodeRecord`: per step, the
        observation, the fault set in ``/episode/status`` and the success flag.
        """
        steps = range(len(record.obs))
        faults = [disabled_fingers(record.faults.get(i, NO_FAULT), AGENT_NAMES) for i in steps]
        successes = [bool(record.successes.get(i, False)) for i in steps]
        return cls.from_observations(record.obs, record.goal, faults, successes, title,
                                     record.seed)

    def info(self, index: int) -> StepInfo:
        """Return the caption of state ``index``."""
        return step_info(index, self.object_poses[index], self.goal_poses[index],
                         self.successes[index], self.faults[index])


def step_info(step: int, object_pose: np.ndarray, goal_pose: np.ndarray, success: bool,
              faults: Sequence[str]) -> StepInfo:
    """Return the caption of one state: its step, rotation error, success and faults."""
    return StepInfo(int(step), float(goal_distance(object_pose, goal_pose)), bool(success),
                    tuple(faults))


def disabled_fingers(faults: str, agents: Sequence[str]) -> tuple[str, ...]:
    """Return the fingers of a fault set as ``/episode/status`` writes it, in agent order.

    ``'none'`` is no finger; ``'thumb,index'`` two.
    """
    named = set(faults.split(',')) - {NO_FAULT}
    return tuple(a for a in agents if a in named)


@dataclasses.dataclass(frozen=True)
class FaultPlan:
    """Fingers disabled from a step of every episode on (none: the healthy hand)."""

    fingers: tuple[str, ...] = ()
    from_step: int = 0

    def timeline(self) -> Callable[[int], frozenset[str]]:
        """Return the fingers disabled at each step, as the evaluator applies them."""
        from magcla_ros.core.evaluation.evaluate import faults_from

        return faults_from(self.fingers, self.from_step)

    @property
    def label(self) -> str:
        """Describe the plan: ``healthy``, ``thumb disabled``, ``thumb disabled at step 50``."""
        if not self.fingers:
            return 'healthy'
        what = ', '.join(self.fingers) + ' disabled'
        return what if self.from_step <= 0 else f'{what} at step {self.from_step}'


def record_episode(policy: Callable[..., np.ndarray], env: Any, seed: int, plan: FaultPlan,
                   steps: int, is_success: Callable[[np.ndarray, np.ndarray], np.ndarray],
                   title: str = '') -> EpisodeStates:
    """Run the evaluator's episode of ``seed`` (``run_trial``) and keep every state."""
    from magcla_ros.core.evaluation.evaluate import run_trial

    agents = env.partition.agents
    observations, goals, faults, successes = [], [], [], []

    def observe(step: int, obs: dict[str, np.ndarray], active: frozenset[str]) -> None:
        observations.append(np.array(obs['observation'], dtype=np.float64))
        goals.append(np.array(obs['desired_goal'], dtype=np.float64))
        faults.append(tuple(a for a in agents if a in active))
        successes.append(bool(is_success(obs['achieved_goal'], obs['desired_goal']) > 0.5))

    run_trial(policy, env, seed, plan.timeline(), steps, is_success, observe=observe)
    return EpisodeStates.from_observations(np.stack(observations), np.stack(goals), faults,
                                           successes, title, seed)


def live_episodes(model_dir: str | os.PathLike[str], seeds: Sequence[int], plan: FaultPlan,
                  title: str = '') -> list[EpisodeStates]:
    """Run the evaluator's episodes of an exported model for ``seeds`` under ``plan``."""
    from magcla_ros.core.evaluation.evaluate import (episode_steps, make_single_env,
                                                     success_function)
    from magcla_ros.core.learning.policy import load_policy, read_manifest

    task = read_manifest(model_dir)['task']
    policy, env = load_policy(model_dir), make_single_env(task)
    steps, is_success = episode_steps(task), success_function(task)
    return [record_episode(policy, env, seed, plan, steps, is_success,
                           f'{title}seed {seed}, {plan.label}')
            for seed in seeds]


def episode_frames(scene: HandScene, episode: EpisodeStates,
                   states: Sequence[int] | None = None) -> list[np.ndarray]:
    """One uncaptioned frame per state of ``episode`` (or per index in ``states``)."""
    indices = range(len(episode)) if states is None else states
    return [scene.frame(episode.joint_positions[i], episode.object_poses[i],
                        episode.goal_poses[i]) for i in indices]
