"""What both experiments share: reproductions played through the real IK, summaries, tables."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from teach_app.learning.fitting import FitResult, fit_session
from teach_app.robot import Rig
from teach_app.session import Session


def fit_models(session: Session, experiment: str, **settings: Any) -> dict[str, FitResult]:
    """The app's own fit of every frame, the models stored in the session
    (:func:`teach_app.learning.fitting.fit_session` with ``settings``); an experiment needs
    them all, so a frame without a model is a RuntimeError that says why."""
    results = fit_session(session, **settings)
    for frame, result in results.items():
        if not result.ok:
            raise RuntimeError(f"the {experiment} model of frame {frame!r} could not be fitted: {result.error}")
    return results


def track(rig: Rig, effector: str, targets: np.ndarray, q0: dict[str, float] | None = None
          ) -> tuple[np.ndarray, dict[str, np.ndarray], float]:
    """Play a reproduction on the robot: IK for every target ``(T, 3)`` or ``(T, 4, 4)`` (world),
    each solve warm-started from the previous one, as the app plays a reproduction back.

    Returns the reached ``(T, 4, 4)`` effector poses, the joint angles (name -> ``(T,)``) and
    the largest position error of the IK (m).
    """
    if q0 is not None:
        rig.reset(q0)
    reached = np.empty((len(targets), 4, 4))
    joints = np.empty((len(targets), len(rig.joint_names)))
    worst = 0.0
    for i, target in enumerate(targets):
        result = rig.solve({effector: target}, restarts=4 if i == 0 else 0)
        reached[i] = result.poses[effector]
        joints[i] = [result.q[j] for j in rig.joint_names]
        worst = max(worst, result.max_error)
    return reached, {j: joints[:, k].copy() for k, j in enumerate(rig.joint_names)}, worst


def mean_std(values: Sequence[np.ndarray]) -> dict[str, list[float]]:
    """``{"mean": [...], "std": [...]}`` over a list of equal-length vectors (std with ddof=1
    when there are several, as for a sample of demonstrations)."""
    arr = np.asarray(values, dtype=np.float64)
    std = arr.std(0, ddof=1) if len(arr) > 1 else np.zeros(arr.shape[1:])
    return {"mean": arr.mean(0).tolist(), "std": std.tolist()}


def format_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A plain-text table with columns padded to their widest cell."""
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def pm(mean: Sequence[float], std: Sequence[float], scale: float = 1.0, digits: int = 0) -> str:
    """``"a+/-b, c+/-d, e+/-f"`` of per-axis mean and std (times ``scale``)."""
    return ", ".join(f"{m * scale:.{digits}f}±{s * scale:.{digits}f}" for m, s in zip(mean, std))
