"""``/hand/markers``: the hand, the object and the goal as a MarkerArray, for Foxglove or RViz.

Built once per simulator and refreshed in place each step (poses only): no URDF needed.
"""
from __future__ import annotations

import numpy as np
from visualization_msgs.msg import Marker, MarkerArray

from magcla_ros.nodes.conversions import HandNames, tick_to_stamp, WORLD_FRAME, write_pose

LINK_RADIUS = 0.008
BODY_RADIUS = 0.012
OBJECT_SIZE = 0.05


class MarkerBuilder:
    """Builds the hand's MarkerArray once and refreshes only the poses each step.

    Spheres at the robot bodies (``data.xpos``), a line list along the kinematic chain, the
    object as a cube at its pose and the goal as a translucent cube at the goal pose: enough to
    see the scene in Foxglove or RViz without a URDF.
    """

    def __init__(self, names: HandNames) -> None:
        self.names = names
        self._body_ids = np.asarray(names.body_ids, dtype=np.int64)
        self._links = [(p, b) for b, p in zip(names.body_ids, names.body_parents)
                       if p in set(names.body_ids)]
        bodies = Marker(ns='hand', id=0, type=Marker.SPHERE_LIST, action=Marker.ADD)
        bodies.scale.x = bodies.scale.y = bodies.scale.z = 2 * BODY_RADIUS
        bodies.color.r, bodies.color.g, bodies.color.b, bodies.color.a = 0.8, 0.7, 0.6, 1.0
        links = Marker(ns='hand', id=1, type=Marker.LINE_LIST, action=Marker.ADD)
        links.scale.x = LINK_RADIUS
        links.color.r, links.color.g, links.color.b, links.color.a = 0.5, 0.5, 0.55, 1.0
        obj = Marker(ns='object', id=2, type=Marker.CUBE, action=Marker.ADD)
        obj.scale.x = obj.scale.y = obj.scale.z = OBJECT_SIZE
        obj.color.r, obj.color.g, obj.color.b, obj.color.a = 0.2, 0.5, 0.9, 1.0
        goal = Marker(ns='goal', id=3, type=Marker.CUBE, action=Marker.ADD)
        goal.scale.x = goal.scale.y = goal.scale.z = OBJECT_SIZE
        goal.color.r, goal.color.g, goal.color.b, goal.color.a = 0.2, 0.9, 0.3, 0.35
        for marker in (bodies, links, obj, goal):
            marker.header.frame_id = WORLD_FRAME
            marker.pose.orientation.w = 1.0
        self._markers = (bodies, links, obj, goal)
        self.message = MarkerArray(markers=list(self._markers))

    def update(self, body_positions: np.ndarray, object_pose: np.ndarray, goal: np.ndarray,
               tick: int) -> MarkerArray:
        """Refresh from ``data.xpos`` (nbody, 3), the object pose (7) and goal (7)."""
        from geometry_msgs.msg import Point

        bodies, links, obj, goal_marker = self._markers
        stamp = tick_to_stamp(tick)
        xpos = np.asarray(body_positions, dtype=np.float64)
        bodies.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                         for p in xpos[self._body_ids]]
        points = []
        for parent, child in self._links:
            for body in (parent, child):
                p = xpos[body]
                points.append(Point(x=float(p[0]), y=float(p[1]), z=float(p[2])))
        links.points = points
        write_pose(obj.pose, object_pose)
        write_pose(goal_marker.pose, goal)
        for marker in self._markers:
            marker.header.stamp = stamp
        return self.message
