"""The task table (block, egg, egg-xyz) and the gymnasium-robotics reference env of each task.

Every task is a rotation-only in-hand manipulation task of gymnasium-robotics' Shadow hand:
100 steps per episode, 20 MuJoCo substeps of 0.002 s per step (0.04 s), a sparse 0 / -1
reward, success when the rotation difference to the goal is below 0.1 rad. The reference env
(:func:`make_reference_env`) is the ground truth that
:class:`~magcla_ros.core.env.hand_env.HandEnv` reproduces bit for bit.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
from typing import Any, Mapping

EPISODE_STEPS = 100
"""Steps per episode (the TimeLimit of the reference envs)."""

N_SUBSTEPS = 20
"""MuJoCo steps per env step (gymnasium-robotics' ``n_substeps``)."""

CONTROL_DT = 0.04
"""Seconds of simulated time per env step: ``N_SUBSTEPS`` x the model's 0.002 s timestep."""

ROTATION_THRESHOLD = 0.1
"""Success when the rotation difference to the goal is below this many radians."""

ROTATION_MODES = ('z', 'xyz')
"""``target_rotation`` modes the fast env implements (both reset and goal sampling use it)."""


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One task: which gymnasium-robotics env it is and how its object and goal are drawn.

    Attributes:
        name: the task's name in this package (``block``, ``egg``, ``egg-xyz``).
        gym_id: the registered gymnasium-robotics env id.
        make_kwargs: keyword arguments given to ``gymnasium.make`` besides the id.
        model_xml: the MJCF file, relative to gymnasium-robotics' ``envs/assets`` folder.
        target_rotation: ``'z'`` (rotation about the vertical axis) or ``'xyz'`` (any axis);
            used both for the initial object rotation and for the goal.
        target_position: ``'ignore'`` for all tasks here (the goal's position is not scored).
        description: one line for help texts.
    """

    name: str
    gym_id: str
    make_kwargs: Mapping[str, Any]
    model_xml: str
    target_rotation: str
    target_position: str
    description: str

    @property
    def model_path(self) -> pathlib.Path:
        """Absolute path of the MJCF file the reference env loads."""
        # Found, not imported: importing gymnasium_robotics registers every env it has (0.4 s
        # of CPU), and an agent node reads this only to know the hand's names.
        spec = importlib.util.find_spec('gymnasium_robotics')
        if spec is None or not spec.submodule_search_locations:
            raise ModuleNotFoundError('gymnasium_robotics is not installed',
                                      name='gymnasium_robotics')
        package = pathlib.Path(next(iter(spec.submodule_search_locations))).resolve()
        return package / 'envs' / 'assets' / self.model_xml


TASKS: dict[str, TaskSpec] = {
    'block': TaskSpec(
        name='block',
        gym_id='HandManipulateBlockRotateZ-v1',
        make_kwargs={},
        model_xml='hand/manipulate_block.xml',
        target_rotation='z',
        target_position='ignore',
        description='rotate a block about the vertical axis (HandManipulateBlockRotateZ-v1)',
    ),
    'egg': TaskSpec(
        name='egg',
        gym_id='HandManipulateEggRotate-v1',
        make_kwargs={'target_rotation': 'z'},
        model_xml='hand/manipulate_egg.xml',
        target_rotation='z',
        target_position='ignore',
        description="rotate an egg about the vertical axis (HandManipulateEggRotate-v1, "
                    "target_rotation='z')",
    ),
    'egg-xyz': TaskSpec(
        name='egg-xyz',
        gym_id='HandManipulateEggRotate-v1',
        make_kwargs={},
        model_xml='hand/manipulate_egg.xml',
        target_rotation='xyz',
        target_position='ignore',
        description='rotate an egg to any orientation (HandManipulateEggRotate-v1)',
    ),
}
"""The tasks by name."""


def get_task(task: str | TaskSpec) -> TaskSpec:
    """Return the spec of ``task`` (a name or a spec); ``ValueError`` naming the known tasks."""
    if isinstance(task, TaskSpec):
        return task
    try:
        return TASKS[task]
    except (KeyError, TypeError):
        raise ValueError(
            f'unknown task {task!r}; known tasks: {", ".join(TASKS)}') from None


def load_hand_model(task: str | TaskSpec) -> Any:
    """Load the task's ``mujoco.MjModel``: its names and partition, for a reader without an env.

    Only MuJoCo and the MJCF file: the nodes, the commands and the bag readers call it without
    loading gymnasium-robotics or torch.
    """
    import mujoco  # local: importing the table must stay light

    return mujoco.MjModel.from_xml_path(str(get_task(task).model_path))


def make_reference_env(task: str | TaskSpec) -> Any:
    """Create the gymnasium-robotics env of ``task``, with its 100-step TimeLimit.

    This is the slow, name-lookup-per-step ground truth; train and run with ``HandEnv``.
    """
    spec = get_task(task)
    import gymnasium as gym  # local: importing the table must not load gymnasium-robotics
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(spec.gym_id, max_episode_steps=EPISODE_STEPS, **dict(spec.make_kwargs))
