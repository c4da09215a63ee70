"""``/hand/markers``: the hand's own meshes, the object and the goal as a MarkerArray.

Foxglove and RViz draw it as MuJoCo does: one mesh marker per visual geom of the hand
(``package://magcla_ros/meshes/hand/*.stl``, the files the package installs; Foxglove fetches
them from ``foxglove_node`` when connected live), the object with its own shape (the block's
cube, the egg's ellipsoid) and the goal, translucent, beside it (``render.yaml``'s
``goal_offset``, as in the pictures: only its rotation is scored, and at its own place it would
hide the object). The message is built and serialized once; each step only the poses and
stamps in its bytes change (:mod:`magcla_ros.core.viz.hand_meshes` computes the poses).
"""
from __future__ import annotations

from typing import Any

import numpy as np
from visualization_msgs.msg import Marker, MarkerArray

from magcla_ros.core.files.config import load_yaml
from magcla_ros.core.viz.hand_meshes import GOAL_RGBA, OBJECT_RGBA, VisualGeoms
from magcla_ros.nodes.conversions import tick_to_stamp, WORLD_FRAME

MARKER_TYPES = {'mesh': Marker.MESH_RESOURCE, 'box': Marker.CUBE, 'sphere': Marker.SPHERE,
                'ellipsoid': Marker.SPHERE, 'cylinder': Marker.CYLINDER}


def _marker(ns: str, index: int, kind: str, scale: np.ndarray,
            rgba: tuple[float, ...] | np.ndarray) -> Marker:
    marker = Marker(ns=ns, id=index, type=MARKER_TYPES[kind], action=Marker.ADD)
    marker.header.frame_id = WORLD_FRAME
    marker.pose.orientation.w = 1.0
    marker.scale.x, marker.scale.y, marker.scale.z = (float(v) for v in scale)
    marker.color.r, marker.color.g, marker.color.b, marker.color.a = (float(v) for v in rgba)
    return marker


class MarkerBuilder:
    """Builds the scene's MarkerArray once; each step writes only poses and stamps into its CDR.

    The message is serialized once with a distinct sentinel in every pose and stamp field, and
    the sentinels' byte offsets are kept: a step writes the new values there and publishes
    the bytes (``Publisher.publish`` takes serialized messages), so neither a Python message
    nor its conversion to C is rebuilt per step.
    """

    def __init__(self, model: Any) -> None:
        self.geoms = VisualGeoms.from_model(model)
        geoms = self.geoms
        self.goal_offset = np.zeros(7)
        self.goal_offset[:3] = load_yaml('render.yaml').get('goal_offset', (0.0, 0.0, 0.0))
        markers = []
        for index in range(geoms.n_robot):
            marker = _marker('hand', index, 'mesh', geoms.scales[index], geoms.rgba[index])
            marker.mesh_resource = geoms.mesh_uri(index)
            markers.append(marker)
        for offset, (ns, rgba) in enumerate((('object', OBJECT_RGBA), ('goal', GOAL_RGBA))):
            index = geoms.n_robot + offset
            markers.append(_marker(ns, index, geoms.shapes[index], geoms.scales[index], rgba))
        self._bytes, self._pose_bytes, self._stamp_bytes = _field_offsets(
            MarkerArray(markers=markers))

    def update(self, data: Any, object_pose: np.ndarray, goal: np.ndarray, tick: int) -> bytes:
        """Return the serialized MarkerArray of a step.

        From the simulator's ``mujoco.MjData`` (the hand's bodies), the object pose and the
        goal (7 each: position, quaternion w, x, y, z).
        """
        poses = np.concatenate([self.geoms.robot_poses(data),
                                self.geoms.scene_poses(object_pose, goal + self.goal_offset)])
        # geometry_msgs/Pose orders x, y, z, then the quaternion's x, y, z, w.
        fields = np.ascontiguousarray(poses[:, [0, 1, 2, 4, 5, 6, 3]], dtype='<f8')
        self._bytes[self._pose_bytes] = fields.view(np.uint8).ravel()
        stamp = tick_to_stamp(tick)
        stamps = np.tile(np.array([stamp.sec, stamp.nanosec], dtype='<u4'), len(poses))
        self._bytes[self._stamp_bytes] = stamps.view(np.uint8)
        return self._bytes.tobytes()


POSE_FIELDS = 7
SENTINEL_BASE = 0x5A5A0000
"""Stamp sentinels: ``SENTINEL_BASE + n``, an integer no other field of the message holds."""


def _field_offsets(message: MarkerArray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Serialize ``message`` with sentinels; return its bytes and the fields' byte indices.

    Returns the CDR as a writable uint8 array, the indices of every pose field's 8 bytes
    (marker by marker, in :data:`POSE_FIELDS` order x, y, z, qx, qy, qz, qw) and of every
    stamp's 4 + 4 bytes (sec, nanosec). Each sentinel must occur exactly once, else
    RuntimeError (the message would be patched in the wrong place).
    """
    from rclpy.serialization import serialize_message

    pose_sentinels, stamp_sentinels = [], []
    for index, marker in enumerate(message.markers):
        # Doubles no real field holds: 1e6 + a fraction that names the field.
        values = [1e6 + (POSE_FIELDS * index + k + 1) / 1024 for k in range(POSE_FIELDS)]
        p, q = marker.pose.position, marker.pose.orientation
        p.x, p.y, p.z, q.x, q.y, q.z, q.w = values
        pose_sentinels.extend(values)
        sec, nanosec = SENTINEL_BASE + 2 * index, SENTINEL_BASE + 2 * index + 1
        marker.header.stamp.sec, marker.header.stamp.nanosec = sec, nanosec
        stamp_sentinels.extend((sec, nanosec))
    data = serialize_message(message)
    if data[1] != 1:
        raise RuntimeError('expected little-endian CDR')

    def offsets(sentinels: list[Any], code: str, width: int) -> np.ndarray:
        found = []
        for value in sentinels:
            pattern = np.array([value], dtype=code).tobytes()
            start = data.find(pattern)
            if start < 0 or data.find(pattern, start + 1) >= 0:
                raise RuntimeError(f'sentinel {value!r} not found exactly once in the CDR')
            found.append(np.arange(start, start + width))
        return np.concatenate(found)

    return (np.frombuffer(bytearray(data), dtype=np.uint8), offsets(pose_sentinels, '<f8', 8),
            offsets(stamp_sentinels, '<u4', 4))
