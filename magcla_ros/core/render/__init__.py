"""Pictures of the hand: a frame from a state, captions, side by side, keyframe strips, videos.

Every picture of this package goes through :meth:`~.scene.HandScene.frame` (a frame from the
hand's joint positions, the object's pose and the goal pose). ``magcla render`` draws the
evaluator's episodes as they run, ``magcla bag render`` a bag's recorded states (no
simulation), ``camera_node`` the graph's latest state. One job per module:

- :mod:`~.settings`: ``config/render.yaml`` (frame size, video rate, camera, captions);
- :mod:`~.opengl`: the offscreen OpenGL backend a renderer opens on (EGL, OSMesa), and the one
  message, naming the Debian packages, where none opens;
- :mod:`~.scene`: :class:`~.scene.HandScene`, the task's model put in a state and drawn;
- :mod:`~.episodes`: an episode's states and captions, recorded from the evaluator's run;
- :mod:`~.compose`: captions, panels side by side, the keyframe strip (the paper's Fig. 6);
- :mod:`~.files`: videos (``.mp4``, ``.gif``) and PNGs written and read back.

The commands, ``camera_node``, the tests and bench/ import the names gathered here. Nothing
outside the render commands and ``camera_node`` imports this package, so the rest of
magcla_ros runs without any OpenGL (``test/test_render.py`` checks it).
"""
from magcla_ros.core.render.compose import (
    caption_lines,
    captioned,
    draw_caption,
    keyframe_steps,
    keyframe_strip,
    side_by_side,
)
from magcla_ros.core.render.episodes import (
    disabled_fingers,
    episode_frames,
    EpisodeStates,
    FaultPlan,
    live_episodes,
    record_episode,
    step_info,
    StepInfo,
)
from magcla_ros.core.render.files import read_video, VIDEO_SUFFIXES, write_png, write_video
from magcla_ros.core.render.opengl import (
    backend_order,
    BACKENDS,
    check_rendering,
    DEBIAN_PACKAGES,
    DEFAULT_BACKENDS,
    open_renderer,
    RenderUnavailable,
    unavailable_message,
)
from magcla_ros.core.render.scene import HandScene, JOINT_POSITIONS, N_JOINTS, OBJECT_POSE
from magcla_ros.core.render.settings import (
    CameraConfig,
    check_size,
    load_render_config,
    MAX_SIZE,
    RenderConfig,
)

__all__ = [
    'backend_order', 'BACKENDS', 'CameraConfig', 'caption_lines', 'captioned', 'check_rendering',
    'check_size', 'DEBIAN_PACKAGES', 'DEFAULT_BACKENDS', 'disabled_fingers', 'draw_caption',
    'episode_frames', 'EpisodeStates', 'FaultPlan', 'HandScene', 'JOINT_POSITIONS',
    'keyframe_steps', 'keyframe_strip', 'live_episodes', 'load_render_config', 'MAX_SIZE',
    'N_JOINTS', 'OBJECT_POSE', 'open_renderer', 'read_video', 'record_episode', 'RenderConfig',
    'RenderUnavailable', 'side_by_side', 'step_info', 'StepInfo', 'unavailable_message',
    'VIDEO_SUFFIXES', 'write_png', 'write_video',
]
