"""What the graph shows in Foxglove and RViz, without ROS: the hand's meshes and the relay.

The two nodes that feed a viewer, ``nodes/markers.py`` (``/hand/markers``) and
``nodes/foxglove_node.py``, keep only their ROS half; what they compute lives here, where it is
tested without a graph:

- :mod:`~.hand_meshes`: the hand's visual geoms as mesh markers (files under ``meshes/hand``)
  and their poses in a state;
- :mod:`~.foxglove_relay`: the graph's topics on Foxglove's WebSocket server, the latched
  state, the ``/fault`` input from the app.

Pictures drawn offscreen by MuJoCo's own renderer (videos, PNGs, ``/hand/image``) are
:mod:`magcla_ros.core.render`. Callers import each name from its module; this package
re-exports nothing.
"""
