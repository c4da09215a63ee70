"""The hand as Foxglove and RViz draw it: its visual meshes, the object's shape, their poses.

The MuJoCo model of gymnasium-robotics draws the hand with mesh geoms (``robot0:V_*``, visual
group 1) whose STL files the package ships in ``meshes/hand`` (installed to
``share/magcla_ros/meshes/hand``). MuJoCo moves a mesh's vertices into the mesh's inertial
frame when it loads the file (``mesh_pos``, ``mesh_quat``); a viewer reads the file as it is.
So each mesh is drawn at its geom's pose composed with the inverse of that offset, scaled by
``mesh_scale``: the file's frame, a fixed pose in its body's frame (:attr:`VisualGeoms.offsets`),
found once. Per step only the bodies' poses (``data.xpos``, ``data.xmat``, ``data.xquat``)
change: two batched matrix products give every mesh's pose.

No ROS here: :mod:`magcla_ros.nodes.markers` turns these into a MarkerArray.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

import numpy as np

from magcla_ros.core.files.shipped import PACKAGE_NAME, package_roots

MESH_FOLDER = 'meshes/hand'
"""Where the meshes are, relative to a package root (the checkout, or share/magcla_ros)."""
PACKAGE_URI = f'package://{PACKAGE_NAME}/'
"""How a marker names a file of the package: ``package://magcla_ros/meshes/hand/F1.stl``."""
VISUAL_GROUP = 1
"""The geom group of the hand's visual meshes (class ``robot0:D_Vizual``)."""
SHAPES = {6: 'box', 2: 'sphere', 4: 'ellipsoid', 5: 'cylinder'}
"""MuJoCo geom types (``mjtGeom``) an object or goal may have, by the name a marker draws."""
MESH_TYPE = 7
"""``mjtGeom.mjGEOM_MESH``."""
OBJECT_RGBA = (0.2, 0.5, 0.9, 1.0)
"""The object's colour in a viewer (its material is a texture a marker cannot carry)."""
GOAL_RGBA = (0.2, 0.9, 0.3, 0.35)
"""The goal's: translucent, so the object shows through where they overlap."""


def right_product_matrices(b: np.ndarray) -> np.ndarray:
    """Return the matrices ``M`` (``(..., 4, 4)``) with ``M @ a == a * b`` for quaternions ``b``.

    Quaternions are (w, x, y, z), the product Hamilton's: ``a * b`` is rotation ``b`` first,
    then ``a``.
    """
    w, x, y, z = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([np.stack([w, -x, -y, -z], axis=-1),
                     np.stack([x, w, z, -y], axis=-1),
                     np.stack([y, -z, w, x], axis=-1),
                     np.stack([z, y, -x, w], axis=-1)], axis=-2)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the Hamilton products ``a * b`` of quaternions (w, x, y, z), row by row."""
    return (right_product_matrices(b) @ np.asarray(a, dtype=np.float64)[..., None])[..., 0]


def quat_matrices(q: np.ndarray) -> np.ndarray:
    """Return the rotation matrices (``(..., 3, 3)``) of unit quaternions (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (``(..., 3)``) by unit quaternions ``q`` (w, x, y, z)."""
    return (quat_matrices(q) @ np.asarray(v, dtype=np.float64)[..., None])[..., 0]


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Return the inverse rotations of unit quaternions (w, x, y, z)."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def compose(position: np.ndarray, quat: np.ndarray, offset_position: np.ndarray,
            offset_quat: np.ndarray) -> np.ndarray:
    """Return the poses (``(n, 7)``: x, y, z, w, x, y, z) of frames at an offset from others."""
    return np.concatenate([position + quat_rotate(quat, offset_position),
                           quat_multiply(quat, offset_quat)], axis=-1)


def mesh_directory() -> pathlib.Path:
    """Return the folder holding the meshes (checkout first, then the installed share/)."""
    for root in package_roots():
        if (root / MESH_FOLDER).is_dir():
            return root / MESH_FOLDER
    raise FileNotFoundError(f'no {MESH_FOLDER} folder in ' + ', '.join(
        str(root) for root in package_roots()))


def package_file(uri: str) -> pathlib.Path | None:
    """Return the installed file a ``package://magcla_ros/...`` URI names, None for no file.

    Only files below the package's own ``meshes`` folder are served: a URI that leaves it
    (``..``) or names another package gets None.
    """
    if not uri.startswith(PACKAGE_URI):
        return None
    relative = pathlib.PurePosixPath(uri[len(PACKAGE_URI):])
    if '..' in relative.parts or relative.is_absolute() or relative.parts[:1] != ('meshes',):
        return None
    for root in package_roots():
        candidate = root / relative
        if candidate.is_file():
            return candidate
    return None


@dataclasses.dataclass(frozen=True)
class VisualGeoms:
    """The geoms a viewer draws, with their fixed poses in their bodies' frames.

    Attributes:
        names: geom names, robot meshes first (model order), then ``object`` and ``target``.
        bodies: the MuJoCo body of each.
        shapes: ``'mesh'`` or one of :data:`SHAPES`' values.
        mesh_files: the STL file name of each mesh (``''`` for a shape).
        scales: ``mesh_scale`` of a mesh; a shape's full extent (twice MuJoCo's half sizes).
        rgba: colour of each, from its material (or the geom's own).
        offsets: ``(n, 7)`` pose of what is drawn in its body's frame: for a mesh its file's
            frame (the geom's pose composed with the inverse of MuJoCo's mesh offset).
        offset_products: ``(n, 4, 4)``: a body's quaternion times this is the geom's
            (:func:`right_product_matrices` of the offsets' quaternions).
    """

    names: tuple[str, ...]
    bodies: np.ndarray
    shapes: tuple[str, ...]
    mesh_files: tuple[str, ...]
    scales: np.ndarray
    rgba: np.ndarray
    offsets: np.ndarray
    offset_products: np.ndarray

    @classmethod
    def from_model(cls, model: Any) -> VisualGeoms:
        """Read the hand's visual meshes and the object's and goal's geoms of a MjModel."""
        import mujoco

        def geom_name(index: int) -> str:
            return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, index) or ''

        robot = [g for g in range(model.ngeom)
                 if geom_name(g).startswith('robot') and model.geom_group[g] == VISUAL_GROUP
                 and model.geom_type[g] == MESH_TYPE]
        scene = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
                 for name in ('object', 'target')]
        if not robot or min(scene) < 0:
            raise ValueError('the model has no visual hand meshes or no object/target geom')
        names, shapes, files, scales, rgba, offsets = [], [], [], [], [], []
        for geom in [*robot, *scene]:
            position = np.array(model.geom_pos[geom], dtype=np.float64)
            quat = np.array(model.geom_quat[geom], dtype=np.float64)
            material = int(model.geom_matid[geom])
            colour = model.mat_rgba[material] if material >= 0 else model.geom_rgba[geom]
            if model.geom_type[geom] == MESH_TYPE:
                mesh = int(model.geom_dataid[geom])
                # MuJoCo holds the vertices as R^T (scale * file - p): the file's frame is the
                # geom's composed with the inverse of (p, R).
                inverse = quat_conjugate(model.mesh_quat[mesh])
                offset = compose(position, quat, -quat_rotate(inverse, model.mesh_pos[mesh]),
                                 inverse)
                path = bytes(model.paths[model.mesh_pathadr[mesh]:]).split(b'\0', 1)[0]
                shapes.append('mesh')
                files.append(path.decode())
                scales.append(np.array(model.mesh_scale[mesh], dtype=np.float64))
            else:
                kind = SHAPES.get(int(model.geom_type[geom]))
                if kind is None:
                    raise ValueError(f'geom {geom_name(geom)}: no marker shape for MuJoCo geom '
                                     f'type {int(model.geom_type[geom])}')
                size = np.array(model.geom_size[geom], dtype=np.float64)
                if kind == 'sphere':
                    size = np.full(3, size[0])
                elif kind == 'cylinder':
                    size = np.array([size[0], size[0], size[1]])
                offset = np.concatenate([position, quat])
                shapes.append(kind)
                files.append('')
                scales.append(2.0 * size)
            names.append(geom_name(geom))
            rgba.append(np.array(colour, dtype=np.float64))
            offsets.append(offset)
        bodies = np.asarray(model.geom_bodyid[[*robot, *scene]], dtype=np.int64)
        return cls(names=tuple(names), bodies=bodies,
                   shapes=tuple(shapes), mesh_files=tuple(files), scales=np.array(scales),
                   rgba=np.array(rgba), offsets=np.array(offsets),
                   offset_products=right_product_matrices(np.array(offsets)[:, 3:]))

    @property
    def n_robot(self) -> int:
        """How many of them are the hand's meshes (the first ones)."""
        return len(self.names) - 2

    def mesh_uri(self, index: int) -> str:
        """Return the ``package://`` URI of geom ``index``'s mesh file."""
        return f'{PACKAGE_URI}{MESH_FOLDER}/{self.mesh_files[index]}'

    def robot_poses(self, data: Any) -> np.ndarray:
        """Return the world poses ``(n_robot, 7)`` of the hand's meshes in a ``mujoco.MjData``.

        Read from the bodies' ``xpos``, ``xmat`` and ``xquat``: what the last kinematics pass
        (``mj_step``'s, ``mj_forward``'s) left there.
        """
        n, bodies = self.n_robot, self.bodies[:self.n_robot]
        rotations = data.xmat[bodies].reshape(n, 3, 3)
        positions = data.xpos[bodies] + (rotations @ self.offsets[:n, :3, None])[..., 0]
        quats = (self.offset_products[:n] @ data.xquat[bodies][..., None])[..., 0]
        return np.concatenate([positions, quats], axis=-1)

    def scene_poses(self, object_pose: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Return the world poses ``(2, 7)`` of the object and goal geoms from their bodies'."""
        import mujoco  # its vector functions: two poses cost less there than in numpy

        out = np.empty((2, 7))
        for row, body, offset in zip(out, (object_pose, goal), self.offsets[self.n_robot:]):
            body = np.asarray(body, dtype=np.float64)
            mujoco.mju_rotVecQuat(row[:3], offset[:3], body[3:])
            row[:3] += body[:3]
            mujoco.mju_mulQuat(row[3:], body[3:], offset[3:])
        return out
