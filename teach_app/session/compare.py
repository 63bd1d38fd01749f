"""What differs between two sessions' contents (tests, and the check of regenerated files)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from teach_app.session.data import Session


def session_differences(a: Session, b: Session, *, atol: float = 0.0) -> list[str]:
    """What differs between two sessions' contents; [] if equal.

    Arrays are compared bit for bit, or with ``atol > 0`` as equal when no entry differs by more
    than ``atol`` (in the array's units). Compares everything a file stores except
    ``modified``/``app_version`` (rewritten on save).
    """
    out: list[str] = []

    def arr(x: Any, y: Any, where: str) -> None:
        if x is None or y is None:
            if (x is None) != (y is None):
                out.append(f"{where}: one is None")
            return
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype != y.dtype or x.shape != y.shape or (
                x.tobytes() != y.tobytes() and not (atol > 0 and np.all(np.abs(x - y) <= atol))):
            out.append(f"{where}: arrays differ ({x.dtype}{x.shape} vs {y.dtype}{y.shape})")

    def amap(x: Mapping, y: Mapping, where: str) -> None:
        if list(x) != list(y):
            out.append(f"{where}: keys {list(x)} vs {list(y)}")
            return
        for k in x:
            arr(x[k], y[k], f"{where}[{k!r}]")

    for attr in ("robot", "notes", "created"):
        if getattr(a, attr) != getattr(b, attr):
            out.append(f"{attr}: {getattr(a, attr)!r} vs {getattr(b, attr)!r}")
    amap(a.landmarks, b.landmarks, "landmarks")
    if len(a.demonstrations) != len(b.demonstrations):
        out.append(f"demonstrations: {len(a.demonstrations)} vs {len(b.demonstrations)}")
    for i, (x, y) in enumerate(zip(a.demonstrations, b.demonstrations)):
        for attr in ("name", "source", "enabled", "uid"):
            if getattr(x, attr) != getattr(y, attr):
                out.append(f"demonstration {i} {attr}: {getattr(x, attr)!r} vs {getattr(y, attr)!r}")
        arr(x.t, y.t, f"demonstration {i} t")
        for attr in ("poses", "joints", "landmarks"):
            amap(getattr(x, attr), getattr(y, attr), f"demonstration {i} {attr}")
    if list(a.models) != list(b.models):
        out.append(f"models: {list(a.models)} vs {list(b.models)}")
    for k in set(a.models) & set(b.models):
        for attr in ("priors", "trans", "means", "covs", "finals", "ends", "goal_mean", "goal_cov"):
            arr(getattr(a.models[k], attr), getattr(b.models[k], attr), f"model {k!r} {attr}")
        if a.models[k].settings != b.models[k].settings:
            out.append(f"model {k!r} settings differ")
    if len(a.reproductions) != len(b.reproductions):
        out.append(f"reproductions: {len(a.reproductions)} vs {len(b.reproductions)}")
    for i, (x, y) in enumerate(zip(a.reproductions, b.reproductions)):
        if x.name != y.name or x.settings != y.settings:
            out.append(f"reproduction {i} name/settings differ")
        arr(x.t, y.t, f"reproduction {i} t")
        arr(x.x, y.x, f"reproduction {i} x")
        arr(x.start, y.start, f"reproduction {i} start")
        amap(x.joints, y.joints, f"reproduction {i} joints")
    return out
