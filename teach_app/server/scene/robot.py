"""A URDF in the scene with a fast joint update: one frame node per URDF joint, the links'
meshes under them, and our own handles of the frames.

viser's ``ViserUrdf`` keeps its joint frames private and recomputes every link transform
through yourdfpy on each update (1.5-6 ms). Here the URDF is drawn the same way (the same
node names, ``<root>/visual/<link>/.../<child link>``) with the frame handles kept, and each
revolute joint frame's rotation is ``R_origin @ Rot(axis, q)`` (its position never changes),
computed for all moved joints at once; only frames whose angle changed are sent.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import viser
import yourdfpy

from teach_app.poses import matrix_to_quat
from teach_app.server.scene.nodes import set_pose


def _axis_angle_matrices(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """``(J, 3, 3)`` rotations about unit ``axes (J, 3)`` by ``angles (J,)`` (Rodrigues)."""
    x, y, z = axes.T
    c, s = np.cos(angles), np.sin(angles)
    C = 1.0 - c
    return np.stack([
        np.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s], -1),
        np.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s], -1),
        np.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C], -1),
    ], -2)


def _node_name(scene: Any, link: str, root: str) -> str:
    """The scene node of URDF ``link``: its chain of parent links below ``root``."""
    names = []
    while link != scene.graph.base_frame:
        names.append(link)
        link = scene.graph.transforms.parents[link]
    return "/".join([root, *names[::-1]])


class RobotView:
    """The URDF at ``urdf_path`` drawn under the scene node ``root``.

    Attributes:
        frame_names: URDF joint name -> its frame's scene node name.
        joint_names: the revolute joints :meth:`update` moves, in URDF order.
    """

    def __init__(self, server: viser.ViserServer, urdf_path: Path, root: str) -> None:
        self.root = root
        path = Path(urdf_path)
        urdf = yourdfpy.URDF.load(path, build_scene_graph=True, build_collision_scene_graph=False, load_meshes=True,
                                  load_collision_meshes=False,
                                  filename_handler=partial(yourdfpy.filename_handler_magic, dir=path.parent))
        visual = f"{root}/visual".replace("//", "/")
        server.scene.add_frame(visual, show_axes=False)  # removed with ``root``
        self._frames = [server.scene.add_frame(_node_name(urdf.scene, joint.child, visual), show_axes=False)
                        for joint in urdf.joint_map.values()]
        self._meshes = []
        for link, mesh in urdf.scene.geometry.items():
            placed = mesh.copy()
            placed.apply_transform(urdf.get_transform(link, urdf.scene.graph.transforms.parents[link]))
            self._meshes.append(server.scene.add_mesh_trimesh(_node_name(urdf.scene, link, visual), placed))
        self.frame_names: dict[str, str] = {}
        handles, origins, axes, names = [], [], [], []
        for joint, frame in zip(urdf.joint_map.values(), self._frames):
            self.frame_names[joint.name] = frame.name
            origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)
            set_pose(frame, origin)  # A revolute joint only turns its frame from here on.
            if joint.type not in ("revolute", "continuous"):
                continue
            handles.append(frame)
            origins.append(origin[:3, :3])
            axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=float)
            axes.append(axis / np.linalg.norm(axis))
            names.append(joint.name)
        self.joint_names = names
        self._handles = handles
        self._origins = np.array(origins).reshape(-1, 3, 3)
        self._axes = np.array(axes).reshape(-1, 3)
        self._q = np.full(len(names), np.nan)

    def update(self, q: dict[str, float]) -> int:
        """Show joint angles ``q`` (name -> rad; missing joints keep their angle). Returns frames sent."""
        new = np.array([q.get(n, 0.0 if np.isnan(old) else old) for n, old in zip(self.joint_names, self._q)],
                       dtype=float)
        changed = np.flatnonzero(~(np.abs(new - self._q) < 1e-9))
        if changed.size == 0:
            return 0
        R = self._origins[changed] @ _axis_angle_matrices(self._axes[changed], new[changed])
        quats = matrix_to_quat(R)
        for k, wxyz in zip(changed, quats):
            self._handles[k].wxyz = wxyz
        self._q = new
        return int(changed.size)

    def remove(self) -> None:
        for node in [*self._frames, *self._meshes]:
            node.remove()
