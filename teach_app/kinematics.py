"""The public name of the robot rigs: ``from teach_app.kinematics import load_rig``.

The code is :mod:`teach_app.robot` (rig, IK and FK in :mod:`teach_app.robot.rig`)::

    rig = load_rig("wam")
    T = rig.fk(rig.ready_q)["racket"]      # (4, 4) world pose
    res = rig.solve({"racket": T})         # res.q, res.errors, res.poses
"""

from __future__ import annotations

from teach_app.robot.rig import IKResult, Rig, load_rig

__all__ = ["IKResult", "Rig", "load_rig"]
