"""``teach-app bench peers --diagnose``: why our default trails the DMP where it does.

Variants of our reproduction that differ in one thing from the defaults — the number of
states (the model selection), the controller's position gain (``kp_max``, and the workspace
box whose worst log-likelihood ``L_min`` scales the adaptive gain), no position loop at all
(the velocity field alone), the gain's shape, the goal attractor — measured on the LASA protocol and on the
5 cm pushes, next to movement_primitives' DMP. Nothing here changes a default.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from teach_app.bench import _lasa
from teach_app.bench._peer_tasks import LASA_STEPS, _Path, fit_by_bic, push_cases, recovery
from teach_app.bench._peers import LibraryDMP, Ours
from teach_app.bench._synthetic import DT
from teach_app.bench.lasa import FAIL_UNITS, until_rest
from teach_app.model import HMM, dtw_distance, gmr, resample

#: name -> (number of states or None for BIC, Reproducer keyword arguments given dt and the
#: training positions).
Variant = tuple[int | None, Callable[[float, np.ndarray], dict]]
VARIANTS: dict[str, Variant] = {
    "defaults (K = 12)": (12, lambda dt, pos: {}),
    "K by BIC over 2..12": (None, lambda dt, pos: {}),
    "K = 8": (8, lambda dt, pos: {}),
    "K = 16": (16, lambda dt, pos: {}),
    "K = 24": (24, lambda dt, pos: {}),
    "kp_max = 0 (the velocity field alone)": (12, lambda dt, pos: {"kp_max": 0.0}),
    "kp_max = 0.25 / dt^2": (12, lambda dt, pos: {"kp_max": 0.25 / dt**2}),
    "workspace = the training positions' box": (12, lambda dt, pos: {"workspace": (pos.min(0), pos.max(0))}),
    "without the goal attractor": (12, lambda dt, pos: {"goal_attractor": False}),
    "the paper's gain shape and box": (12, lambda dt, pos: {"gain": "paper"}),
    "neither (the defaults before issue 17)": (12, lambda dt, pos: {"goal_attractor": False, "gain": "paper"}),
}


def _dtw(x: np.ndarray, dt: float, refs: Sequence) -> float:
    dx = np.gradient(x, dt, axis=1)
    return float(np.median([dtw_distance(resample(until_rest(a, da), 100), r.pos) for a, da, r in zip(x, dx, refs)]))


def lasa(path, shapes: Sequence[str]) -> list[dict]:
    """Per variant: failed shapes, median DTW / floor, shapes at most the DMP's DTW; also from
    the training starts (in-sample), and the GMR velocity field's error at the test positions
    relative to the demonstrated speed."""
    rows: dict[str, dict[str, list]] = {}
    floors = []
    for name in shapes:
        demos = [_lasa.downsample(d, 100) for d in _lasa.load_shape(path, name)]
        train, test = demos[:4], demos[4:]
        data, dt = [d.data for d in train], train[0].dt
        pos = np.concatenate([d.pos for d in train])
        floors.append(float(np.median([min(dtw_distance(t.pos, d.pos) for d in train) for t in test])))
        starts, in_sample = np.stack([t.pos[0] for t in test]), np.stack([d.pos[0] for d in train])
        dmp = LibraryDMP(data, dt)
        ref = _dtw(dmp.rollout(starts, dmp.horizon), dt, test)
        models: dict = {}
        results = {"mp DMP": (ref, _dtw(dmp.rollout(in_sample, dmp.horizon), dt, train), False, np.nan)}
        for variant, (k, kwargs) in VARIANTS.items():
            if k not in models:
                models[k] = HMM(k).fit(data) if k else fit_by_bic(data)
            model = models[k]
            peer = Ours(model, dt, **kwargs(dt, pos))
            x = peer.rollout(starts, LASA_STEPS)
            vel, _ = gmr(model.means, model.covs, np.concatenate([t.pos for t in test]), [0, 1], [2, 3])
            demo_vel = np.concatenate([t.vel for t in test])
            results[variant] = (_dtw(x, dt, test), _dtw(peer.rollout(in_sample, LASA_STEPS), dt, train),
                                bool(np.linalg.norm(x[:, -1], axis=1).max() > FAIL_UNITS or not np.all(np.isfinite(x))),
                                float(np.linalg.norm(vel - demo_vel) / np.linalg.norm(demo_vel)))
        for variant, (d, d_in, failed, field) in results.items():
            r = rows.setdefault(variant, {"dtw": [], "in": [], "failed": [], "field": [], "le": []})
            r["dtw"].append(d), r["in"].append(d_in), r["failed"].append(failed), r["field"].append(field)
            r["le"].append(d <= ref)
    floor = float(np.median(floors))
    return [{"variant": v, "failed": int(np.sum(r["failed"])), "dtw / floor": float(np.median(r["dtw"]) / floor),
             "from training starts: dtw / floor": float(np.median(r["in"]) / floor),
             "shapes <= mp DMP": int(np.sum(r["le"])),
             "field error / speed": float(np.median(r["field"])) if v != "mp DMP" else ""}
            for v, r in rows.items()]


def pushes(demos: Sequence[np.ndarray], size: float = 0.05) -> list[dict]:
    """Per variant (K by BIC): 5 cm pushes, how many never come back within 1 cm, the median
    final error, and the adaptive gain ``kp / kp_max`` half a second after the push."""
    model = fit_by_bic(demos)
    pos = np.concatenate([d[:, :2] for d in demos])
    path = _Path(demos)
    goal = np.mean([d[-1, :2] for d in demos], axis=0)
    starts, cases = push_cases(demos, (size,))
    at, push = cases[size]
    table = {int(t): np.where((at == t)[:, None], push, 0.0) for t in np.unique(at)}
    n = 2 * int(np.mean([len(d) for d in demos]))
    rows = []
    for variant in ("defaults (K = 12)", "kp_max = 0.25 / dt^2", "workspace = the training positions' box",
                    "without the goal attractor", "the paper's gain shape and box",
                    "neither (the defaults before issue 17)"):
        peer = Ours(model, DT, **VARIANTS[variant][1](DT, pos))
        ro = peer.reproducer.rollout(starts, n, perturb=table)
        first, _ = recovery(path.distance(ro.x), at, DT)
        later = np.minimum(at + int(0.5 / DT), n)
        gain = ro.kp[np.arange(len(at)), later] / max(peer.reproducer.kp_max, 1e-300)
        rows.append({"variant": variant.replace(" (K = 12)", f" (K = {model.n_states} by BIC)"),
                     "never back within 1 cm": f"{int(np.sum(np.isinf(first)))}/{len(at)}",
                     "median final error cm": float(100 * np.median(np.linalg.norm(ro.x[:, -1] - goal, axis=1))),
                     "kp / kp_max 0.5 s after": float(np.median(gain))})
    return rows
