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
- :mod:`~.foxglove_preview`: the Foxglove layout's panels drawn from a bag (the picture of
  ``docs/graph.md``).

Callers import each name from its module; this package re-exports nothing. Nothing outside
the render commands and ``camera_node`` imports it, so the rest of magcla_ros runs without any
OpenGL (``test/test_render.py`` checks it).
"""
