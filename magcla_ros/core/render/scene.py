"""The scene: the task's MuJoCo hand put in a given state and drawn from a fixed camera.

:meth:`HandScene.frame` takes the 24 joint positions, the object's pose and the goal pose (what
the graph publishes on ``/hand/joint_states``, ``/object/odom`` and ``/object/goal_pose``, and
what bags hold), puts a private copy of the task's model in that state, runs ``mj_forward`` and
renders RGB with ``mujoco.Renderer`` from the camera of ``config/render.yaml``. The goal is the
model's translucent target object, drawn beside the object (only its rotation is scored).
"""
from __future__ import annotations

import atexit
import weakref
from typing import Any

import numpy as np

from magcla_ros.core.hand_env import GOAL_DIM, OBJECT_JOINT, OBS_DIM, ROBOT_JOINT_PREFIX
from magcla_ros.core.render.opengl import open_renderer
from magcla_ros.core.render.settings import check_size, load_render_config, RenderConfig

N_JOINTS = 24
"""Robot joints: HandEnv's observation is 24 positions, 24 velocities, object twist 6, pose 7."""
JOINT_POSITIONS = slice(0, N_JOINTS)
OBJECT_POSE = slice(OBS_DIM - GOAL_DIM, OBS_DIM)
GOAL_JOINT = 'target:joint'


class HandScene:
    """The task's hand, drawn in any state from a fixed camera.

    ``frame(joint_positions, object_pose, goal_pose)`` returns a ``(height, width, 3)`` uint8
    RGB image. Poses are position and quaternion (w, x, y, z), as in the observation.
    """

    def __init__(self, task: str = 'block', width: int | None = None,
                 height: int | None = None, config: RenderConfig | None = None) -> None:
        import mujoco

        from magcla_ros.core.tasks import get_task

        self.config = config or load_render_config()
        self.width = int(self.config.width if width is None else width)
        self.height = int(self.config.height if height is None else height)
        check_size(self.width, self.height)
        self.task = get_task(task)
        self.model = mujoco.MjModel.from_xml_path(str(self.task.model_path))
        self.data = mujoco.MjData(self.model)
        model = self.model
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ''
                 for j in range(model.njnt)]
        # The observation's selection and order (HandEnv, gymnasium-robotics' robot_get_obs).
        robot = [j for j, name in enumerate(names) if name.startswith(ROBOT_JOINT_PREFIX)]
        if len(robot) != N_JOINTS:
            raise ValueError(f'{self.task.model_path}: {len(robot)} robot joints, expected '
                             f'{N_JOINTS}')
        self._joint_qpos = np.asarray(model.jnt_qposadr[robot], dtype=np.int64)
        self._object_qpos = self._free_joint(OBJECT_JOINT)
        self._goal_qpos = self._free_joint(GOAL_JOINT)
        self._goal_offset = np.zeros(GOAL_DIM)
        self._goal_offset[:3] = self.config.goal_offset
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = self.config.camera.lookat
        self.camera.distance = self.config.camera.distance
        self.camera.azimuth = self.config.camera.azimuth
        self.camera.elevation = self.config.camera.elevation
        self.renderer, self.backend = open_renderer(model, self.width, self.height)
        _track(self)

    def _free_joint(self, name: str) -> slice:
        import mujoco

        joint = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if joint < 0 or self.model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f'{self.task.model_path}: no free joint {name!r}')
        address = int(self.model.jnt_qposadr[joint])
        return slice(address, address + 7)

    def frame(self, joint_positions: np.ndarray, object_pose: np.ndarray,
              goal_pose: np.ndarray) -> np.ndarray:
        """Render the hand with these joint positions (24), object pose (7) and goal (7)."""
        import mujoco

        joints = _checked(joint_positions, N_JOINTS, 'joint positions')
        obj = _checked(object_pose, GOAL_DIM, 'object pose')
        goal = _checked(goal_pose, GOAL_DIM, 'goal pose')
        qpos = self.data.qpos
        qpos[self._joint_qpos] = joints
        qpos[self._object_qpos] = obj
        qpos[self._goal_qpos] = goal + self._goal_offset
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, self.camera)
        return self.renderer.render()

    def frame_of_observation(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Render the state of one HandEnv observation (61) with its desired goal (7)."""
        observation = _checked(observation, OBS_DIM, 'observation')
        return self.frame(observation[JOINT_POSITIONS], observation[OBJECT_POSE], goal)

    def close(self) -> None:
        """Free the GL context."""
        renderer, self.renderer = getattr(self, 'renderer', None), None
        if renderer is not None:
            renderer.close()

    def __enter__(self) -> HandScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_OPEN_SCENES: weakref.WeakSet[HandScene] = weakref.WeakSet()
_CLOSE_AT_EXIT: list[bool] = []


def _track(scene: HandScene) -> None:
    """Close ``scene`` at exit, before MuJoCo's EGL module terminates its display.

    Registered after the backend was imported (its own exit handler), so it runs first; a
    renderer freed after that raises EGL errors from ``__del__``.
    """
    _OPEN_SCENES.add(scene)
    if not _CLOSE_AT_EXIT:
        atexit.register(_close_open_scenes)
        _CLOSE_AT_EXIT.append(True)


def _close_open_scenes() -> None:
    for scene in list(_OPEN_SCENES):
        scene.close()


def _checked(values: Any, size: int, what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (size,):
        raise ValueError(f'{what}: expected {size} numbers, got shape {array.shape}')
    if not np.isfinite(array).all():
        raise ValueError(f'{what}: NaN or inf')
    return array
