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
import numpy as np

from magcla_ros.core.env.hand_env import GOAL_DIM, OBS_DIM
from magcla_ros.core.env.posed_hand import (checked, JOINT_POSITIONS, N_JOINTS, OBJECT_POSE,
                                            PosedHand)
from magcla_ros.core.render.opengl import open_renderer
from magcla_ros.core.render.settings import check_size, load_render_config, RenderConfig

__all__ = ['HandScene', 'JOINT_POSITIONS', 'N_JOINTS', 'OBJECT_POSE']


class HandScene:
    """The task's hand, drawn in any state from a fixed camera.

    ``frame(joint_positions, object_pose, goal_pose)`` returns a ``(height, width, 3)`` uint8
    RGB image. Poses are position and quaternion (w, x, y, z), as in the observation.
    """

    def __init__(self, task: str = 'block', width: int | None = None,
                 height: int | None = None, config: RenderConfig | None = None) -> None:
        import mujoco

        self.config = config or load_render_config()
        self.width = int(self.config.width if width is None else width)
        self.height = int(self.config.height if height is None else height)
        check_size(self.width, self.height)
        self.hand = PosedHand(task)
        self.task, self.model, self.data = self.hand.task, self.hand.model, self.hand.data
        self._goal_offset = np.zeros(GOAL_DIM)
        self._goal_offset[:3] = self.config.goal_offset
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = self.config.camera.lookat
        self.camera.distance = self.config.camera.distance
        self.camera.azimuth = self.config.camera.azimuth
        self.camera.elevation = self.config.camera.elevation
        self.renderer, self.backend = open_renderer(self.model, self.width, self.height)
        _track(self)

    def frame(self, joint_positions: np.ndarray, object_pose: np.ndarray,
              goal_pose: np.ndarray) -> np.ndarray:
        """Render the hand with these joint positions (24), object pose (7) and goal (7)."""
        self.hand.pose(joint_positions, object_pose, goal_pose, self._goal_offset)
        self.renderer.update_scene(self.data, self.camera)
        return self.renderer.render()

    def frame_of_observation(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Render the state of one HandEnv observation (61) with its desired goal (7)."""
        observation = checked(observation, OBS_DIM, 'observation')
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
