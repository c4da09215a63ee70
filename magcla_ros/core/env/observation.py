"""The observation's layout and the step clock: what every state is sized, named and stamped by.

The hand observation is gymnasium-robotics' 61-vector: 24 robot joint positions, their 24
velocities, the object's velocity (linear 3, angular 3) and its pose (position 3, quaternion
w, x, y, z); the goal is a pose (7). :class:`HandNames` reads the names behind those entries
from the MuJoCo model once.

Every step of a run has a *tick*, ``tick = episode * TICKS_PER_EPISODE + step`` (step 0..100;
step 100 is the terminal state of an episode), so the tick alone says the episode and the step:
the graph's messages are stamped ``tick * 0.04 s`` and a bag's records are aligned by it.

Light on purpose (no gymnasium, no torch, MuJoCo only inside :meth:`HandNames.from_model`): the
agent nodes, the message conversions and the bag readers import it.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from magcla_ros.core.env.tasks import CONTROL_DT, EPISODE_STEPS

N_ROBOT_JOINTS = 24
"""Robot joints in the observation (``robot0:*``, model order): positions, then velocities."""
OBS_DIM = 2 * N_ROBOT_JOINTS + 6 + 7
"""The observation's size (61): joint positions and velocities, object velocity and pose."""
GOAL_DIM = 7
"""The goal's size: the desired object pose (position 3, quaternion w, x, y, z)."""

STEP_NS = int(round(CONTROL_DT * 1e9))
"""Nanoseconds of simulated time per step (40 ms)."""
TICKS_PER_EPISODE = EPISODE_STEPS + 1
"""Ticks reserved per episode: steps 0..EPISODE_STEPS (the last is the terminal state)."""


def tick_of(episode: int, step: int) -> int:
    """Tick of ``step`` (0..EPISODE_STEPS) of episode ``episode`` (0-based)."""
    if episode < 0 or not 0 <= step <= EPISODE_STEPS:
        raise ValueError(f'no tick for episode {episode} step {step}')
    return episode * TICKS_PER_EPISODE + step


def split_tick(tick: int) -> tuple[int, int]:
    """(episode, step) of a tick."""
    return divmod(int(tick), TICKS_PER_EPISODE)


@dataclasses.dataclass(frozen=True)
class HandNames:
    """The names the messages carry, read once from the MuJoCo model.

    Attributes:
        joints: the 24 robot joint names (``robot0:WRJ1`` ...), in observation order.
        bodies: robot body names (for markers), in model order.
        body_ids: their MuJoCo body ids.
        body_parents: the parent body id of each (for the link lines).
        object_body: MuJoCo id of the object body.
    """

    joints: tuple[str, ...]
    bodies: tuple[str, ...]
    body_ids: tuple[int, ...]
    body_parents: tuple[int, ...]
    object_body: int

    @classmethod
    def from_model(cls, model: Any) -> HandNames:
        """Read the names of a ``mujoco.MjModel`` (what ``HandEnv.model`` is)."""
        import mujoco  # local: the tick and size users import this module without MuJoCo

        def name(kind: Any, index: int) -> str:
            return mujoco.mj_id2name(model, kind, index) or ''

        # The same selection as the observation (gymnasium-robotics' robot_get_obs).
        joints = tuple(name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)
                       if name(mujoco.mjtObj.mjOBJ_JOINT, j).startswith('robot'))
        if len(joints) != N_ROBOT_JOINTS:
            raise ValueError(f'expected {N_ROBOT_JOINTS} robot joints, got {len(joints)}')
        bodies = [(b, name(mujoco.mjtObj.mjOBJ_BODY, b)) for b in range(model.nbody)]
        robot = [(b, n) for b, n in bodies if n.startswith('robot')]
        object_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, 'object')
        return cls(
            joints=joints,
            bodies=tuple(n for _, n in robot),
            body_ids=tuple(b for b, _ in robot),
            body_parents=tuple(int(model.body_parentid[b]) for b, _ in robot),
            object_body=int(object_body),
        )
