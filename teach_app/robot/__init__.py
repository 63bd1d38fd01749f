"""Robots: rigs read from ``robots/<name>/`` (URDF + rig.toml), placo IK and FK.

:mod:`teach_app.robot.rig` (``Rig``, ``load_rig``: IK and FK), :mod:`teach_app.robot.config`
(``rig.toml``), :mod:`teach_app.robot.urdf_gen` (the URDFs from the manuals' numbers;
``docs/robots.md``). ``teach_app.kinematics`` is the public name of the rig module.
"""

from __future__ import annotations

from teach_app.robot.config import RigConfigError, load_rig_config, pose_matrix
from teach_app.robot.rig import IKResult, Rig, load_rig

__all__ = ["IKResult", "Rig", "RigConfigError", "load_rig", "load_rig_config", "pose_matrix"]
