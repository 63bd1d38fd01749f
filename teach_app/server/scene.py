"""The 3D scene of one rig: robot, props, companions, landmark and effector gizmos, demo lines.

Node names (the public contract): ``/gizmos/<robot>/<effector>`` (effector gizmos),
``/landmarks/<name>`` (landmark gizmos), ``/demos/<i>`` (one line per demonstration). The robot
hangs under ``/robot`` (base frame of the rig), its links as ViserUrdf's joint frames.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
from viser.extras import ViserUrdf

from teach_app.poses import matrix_to_pose, matrix_to_quat

ROBOT_ROOT = "/robot"


def demo_color(i: int) -> tuple[int, int, int]:
    """A distinct RGB colour for demonstration ``i`` (golden-ratio hues)."""
    r, g, b = colorsys.hsv_to_rgb((0.08 + 0.618034 * i) % 1.0, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def _rgb(color: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * float(c))) for c in color[:3])  # type: ignore[return-value]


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


class RobotView:
    """A URDF drawn with ViserUrdf, with a fast joint update.

    ViserUrdf.update_cfg recomputes every link transform through yourdfpy (1.5-6 ms). Here
    each revolute joint frame's rotation is ``R_origin @ Rot(axis, q)`` (its position never
    changes), computed for all moved joints at once, and only frames whose angle changed are
    sent.
    """

    def __init__(self, server: viser.ViserServer, urdf_path: Any, root: str) -> None:
        self.root = root
        self._urdf = ViserUrdf(server, urdf_path, root_node_name=root)
        frames = self._urdf._joint_frames  # One frame per URDF joint, in joint_map order.
        self.frame_names: dict[str, str] = {}
        handles, origins, axes, names = [], [], [], []
        for joint, frame in zip(self._urdf._urdf.joint_map.values(), frames):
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
        self._urdf.remove()


@dataclass
class RigScene:
    """Handles of everything drawn for one rig."""

    robot: RobotView
    effector_gizmos: dict[str, viser.TransformControlsHandle]
    landmark_gizmos: dict[str, viser.TransformControlsHandle]
    nodes: list[Any] = field(default_factory=list)
    companions: dict[str, RobotView] = field(default_factory=dict)
    demo_lines: list[Any] = field(default_factory=list)

    def remove(self) -> None:
        """Remove the scene's top-level nodes (viser removes their children with them)."""
        for line in self.demo_lines:
            line.remove()
        self.demo_lines.clear()
        for handle in [*self.effector_gizmos.values(), *self.landmark_gizmos.values(), *self.nodes]:
            if not handle.name.startswith("/landmarks/"):  # Children of the landmark gizmos go with them.
                handle.remove()


def set_pose(handle: Any, T: np.ndarray) -> None:
    """Place a scene node at the ``(4, 4)`` pose ``T`` (in its parent frame)."""
    handle.wxyz = matrix_to_quat(T[:3, :3])
    handle.position = T[:3, 3]


def _add_prop(server: viser.ViserServer, name: str, prop: Any, T: np.ndarray) -> Any:
    pose = matrix_to_pose(T)
    kwargs = dict(color=_rgb(prop.color), wxyz=pose[3:], position=pose[:3])
    if prop.kind == "box":
        return server.scene.add_box(name, dimensions=tuple(prop.size), **kwargs)
    if prop.kind == "cylinder":
        return server.scene.add_cylinder(name, radius=prop.radius, height=prop.length, **kwargs)
    return server.scene.add_icosphere(name, radius=prop.radius, subdivisions=3, **kwargs)


def scene_extent(rig: Any) -> tuple[np.ndarray, float]:
    """Centre ``(3,)`` and radius (m) of what the camera should frame."""
    points = [rig.base_pose[:3, 3]] + [T[:3, 3] for T in rig.fk(rig.ready_q).values()]
    points += [lm.pose[:3, 3] for lm in rig.landmarks.values()]
    points = np.array(points)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    radius = max(float(np.max(np.linalg.norm(points - centre, axis=1))), 0.3)
    return centre, radius


def frame_camera(target: viser.ViserServer | viser.ClientHandle, rig: Any) -> None:
    """Point the (initial) camera at the rig from the front-left, far enough to see it all."""
    centre, radius = scene_extent(rig)
    direction = np.array([1.6, -1.2, 0.8])
    position = centre + direction / np.linalg.norm(direction) * radius * 3.2
    camera = target.initial_camera if isinstance(target, viser.ViserServer) else target.camera
    camera.look_at = centre
    camera.position = position
    camera.up_direction = (0.0, 0.0, 1.0)


def build_scene(server: viser.ViserServer, rig: Any, q: dict[str, float],
                landmark_poses: dict[str, np.ndarray]) -> RigScene:
    """Draw ``rig`` with joint angles ``q`` and landmarks at ``landmark_poses`` (name -> (4, 4))."""
    centre, radius = scene_extent(rig)
    nodes: list[Any] = [server.scene.add_grid("/ground", width=6.0, height=6.0, cell_size=0.1, section_size=0.5,
                                             position=(0.0, 0.0, 0.0))]
    base = server.scene.add_frame(ROBOT_ROOT, show_axes=False)  # Removing it removes the robot.
    set_pose(base, rig.base_pose)
    nodes.append(base)
    robot = RobotView(server, rig.urdf_path, ROBOT_ROOT)
    robot.update(q)

    attached: dict[str, str] = {}  # prop/companion name -> landmark it moves with
    for lm in rig.landmarks.values():
        for prop in rig.props:
            if getattr(prop, "landmark", None) == lm.name:
                attached[prop.name] = lm.name
        if lm.companion is not None:
            attached[lm.companion] = lm.name

    gizmo_scale = float(np.clip(0.35 * radius, 0.08, 0.3))
    landmark_gizmos = {}
    for lm in rig.landmarks.values():
        T = landmark_poses.get(lm.name, lm.pose)
        handle = server.scene.add_transform_controls(
            f"/landmarks/{lm.name}", scale=0.7 * gizmo_scale, disable_rotations=lm.companion is None,
            depth_test=False, opacity=0.8)
        set_pose(handle, T)
        landmark_gizmos[lm.name] = handle
        nodes.append(server.scene.add_label(f"/landmarks/{lm.name}/label", lm.name, position=(0.0, 0.0, 0.06)))

    for prop in rig.props:
        if prop.name in attached:
            lm = rig.landmarks[attached[prop.name]]
            nodes.append(_add_prop(server, f"/landmarks/{lm.name}/{prop.name}", prop,
                                   np.linalg.inv(lm.pose) @ prop.pose))
        else:
            nodes.append(_add_prop(server, f"/props/{prop.name}", prop, prop.pose))

    companions = {}
    for comp in rig.companions.values():
        if comp.name in attached:
            lm = rig.landmarks[attached[comp.name]]
            root = f"/landmarks/{lm.name}/{comp.name}"
            frame = server.scene.add_frame(root, show_axes=False)
            set_pose(frame, np.linalg.inv(lm.offset))
        else:
            root = f"/companions/{comp.name}"
            frame = server.scene.add_frame(root, show_axes=False)
            set_pose(frame, comp.pose)
        nodes.append(frame)
        companions[comp.name] = RobotView(server, comp.urdf_path, root)
        companions[comp.name].update({})

    effector_gizmos = {}
    reached = rig.fk(q)
    for name, spec in rig.effector_specs.items():
        handle = server.scene.add_transform_controls(
            f"/gizmos/{rig.name}/{name}", scale=gizmo_scale, disable_rotations=spec.mode == "position",
            depth_test=False)
        set_pose(handle, reached[name])
        effector_gizmos[name] = handle
    return RigScene(robot=robot, effector_gizmos=effector_gizmos, landmark_gizmos=landmark_gizmos,
                    nodes=nodes, companions=companions)


def draw_demonstrations(server: viser.ViserServer, scene: RigScene, demonstrations: Sequence[Any]) -> None:
    """One ``/demos/<i>`` line per demonstration (all its effectors), in its own colour; disabled dimmed."""
    for line in scene.demo_lines:
        line.remove()
    scene.demo_lines.clear()
    for i, demo in enumerate(demonstrations):
        segments = [np.stack([p[:-1, :3], p[1:, :3]], axis=1) for p in demo.poses.values() if len(p) > 1]
        if not segments:
            continue
        points = np.concatenate(segments).astype(np.float32)
        color = demo_color(i) if demo.enabled else (150, 150, 150)
        scene.demo_lines.append(server.scene.add_line_segments(
            f"/demos/{i}", points=points, colors=color, thickness=0.004))
