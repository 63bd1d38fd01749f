"""Everything the teaching page draws in the 3D scene, by what it shows.

- :mod:`.rig`: one rig's robot, props, companions and gizmos (``/robot``, ``/gizmos/<robot>/<effector>``,
  ``/landmarks/<name>``, ``/props/<name>``, ``/companions/<name>``), the ``/gizmos/start`` gizmo
  and the camera;
- :mod:`.robot`: a URDF with a fast joint update (:class:`RobotView`);
- :mod:`.lines`: ``/demos/<i>``, ``/reproductions/<i>``, ``/dmp/<i>``;
- :mod:`.model`: ``/model/<frame>`` with its ``gaussians`` ellipsoids;
- :mod:`.nodes`: placing a node (:func:`set_pose`).

The model panel's charts are :mod:`teach_app.charts`.
"""

from __future__ import annotations

from teach_app.server.scene.lines import ReproductionLines, demo_color, draw_demonstrations
from teach_app.server.scene.model import ModelView, ellipsoids, state_color
from teach_app.server.scene.nodes import set_pose
from teach_app.server.scene.rig import START, RigScene, add_start_gizmo, build_scene, frame_camera, scene_extent
from teach_app.server.scene.robot import RobotView

__all__ = ["START", "ModelView", "ReproductionLines", "RigScene", "RobotView", "add_start_gizmo", "build_scene",
           "demo_color", "draw_demonstrations", "ellipsoids", "frame_camera", "scene_extent", "set_pose", "state_color"]
