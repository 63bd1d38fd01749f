"""The 3D scene of one rig: robot, props, companions, landmark and effector gizmos.

Node names (the public contract): ``/gizmos/<robot>/<effector>`` (effector gizmos),
``/landmarks/<name>`` (landmark gizmos, with the props and companions that move with them);
the robot hangs under ``/robot`` (base frame of the rig), its links under their joint frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser

from teach_app.poses import matrix_to_pose
from teach_app.server.scene.nodes import set_pose
from teach_app.server.scene.robot import RobotView

ROBOT_ROOT = "/robot"
#: The start point of a reproduction.
START = "/gizmos/start"


def _rgb(color: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * float(c))) for c in color[:3])  # type: ignore[return-value]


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
        """Remove every node drawn for the rig -- the props that move with a landmark (the
        WAM's ball, stick and stand) and the effector gizmos' ``/gizmos/<robot>`` frame
        included -- children before their parents, so nothing is removed twice and no client
        keeps an orphan. The robot's links go with ``/robot``."""
        handles = [*self.demo_lines, *self.effector_gizmos.values(), *self.landmark_gizmos.values(), *self.nodes]
        for handle in sorted(handles, key=lambda h: h.name.count("/"), reverse=True):
            handle.remove()
        self.demo_lines.clear()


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
    # Position first: a tab's camera keeps its view direction when moved (look_at moves along),
    # so the point to look at is set after it.
    camera.position = position
    camera.look_at = centre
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
    # The gizmos' own parent frame: removing the scene removes it (viser would otherwise leave
    # an empty /gizmos/<previous robot> behind).
    nodes.append(server.scene.add_frame(f"/gizmos/{rig.name}", show_axes=False))
    reached = rig.fk(q)
    for name, spec in rig.effector_specs.items():
        handle = server.scene.add_transform_controls(
            f"/gizmos/{rig.name}/{name}", scale=gizmo_scale, disable_rotations=spec.mode == "position",
            depth_test=False)
        set_pose(handle, reached[name])
        effector_gizmos[name] = handle
    return RigScene(robot=robot, effector_gizmos=effector_gizmos, landmark_gizmos=landmark_gizmos,
                    nodes=nodes, companions=companions)


def add_start_gizmo(server: viser.ViserServer) -> viser.TransformControlsHandle:
    """The :data:`START` gizmo (position only), labelled "start"."""
    gizmo = server.scene.add_transform_controls(START, scale=0.12, disable_rotations=True, depth_test=False,
                                                opacity=0.9)
    server.scene.add_label(f"{START}/label", "start", position=(0.0, 0.0, 0.04))
    return gizmo
