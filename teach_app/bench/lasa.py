"""``teach-app bench lasa --data DIR``: fidelity on the LASA handwriting shapes (docs/method.md section 7).

Protocol: 26 single-pattern shapes; train on demonstrations 1-4, reproduce from the starts of
demonstrations 5-7; 100 samples per demonstration including the last; the file's velocities.
Per shape: DTW distance to the test demonstration (the reproduction from its start until it
comes to rest, resampled to 100 points), final error to the target, swept error
area, velocity RMSE and direction error of the model's velocity field at the test positions.
The floor is the DTW from each test demonstration to its nearest training demonstration.
Several controller variants are compared; the per-shape table is for the first one.
"""

from __future__ import annotations

import argparse

import numpy as np

from teach_app.bench import _lasa, report
from teach_app.model import (HMM, PAPER, Reproducer, direction_error, dtw_distance, gmr, resample, rmse,
                             select_n_states, swept_error_area)
from teach_app.model.selection import DEFAULT_CRITERION

#: Controller variants compared (name -> Reproducer keyword arguments).
VARIANTS: dict[str, dict] = {
    "defaults": {},
    "paper": PAPER,
    "defaults without start offset (emission weight 0.03)": {"start_offset": False, "emission_weight": 0.03},
    "paper, emission weight 0.03": {**PAPER, "emission_weight": 0.03},
    "defaults, emission weight 1": {"emission_weight": 1.0},
    "defaults without forward pull": {"forward_pull": False},
    "defaults without goal attractor": {"goal_attractor": False},
    "defaults with the paper's gain": {"gain": "paper"},
    "basic controller": {"controller": "basic"},
}
FAIL_UNITS = 5.0  # a reproduction ending further than this (mm) from the target failed


def until_rest(x: np.ndarray, dx: np.ndarray, fraction: float = 0.01) -> np.ndarray:
    """``x (T, P)`` up to the last sample whose speed is above ``fraction`` of the peak speed."""
    speed = np.linalg.norm(dx, axis=1)
    moving = np.flatnonzero(speed > fraction * speed.max())
    return x[: (moving[-1] + 2 if len(moving) else len(x))]


def evaluate_shape(path, name: str, n_states: int | None, variants: dict[str, dict]) -> dict[str, dict]:
    demos = [_lasa.downsample(d, 100) for d in _lasa.load_shape(path, name)]
    train, test = demos[:4], demos[4:]
    data = [d.data for d in train]
    dt = train[0].dt
    model = HMM(n_states).fit(data) if n_states else select_n_states(data, range(2, 13), dt=dt)[0]
    floor = float(np.median([min(dtw_distance(t.pos, d.pos) for d in train) for t in test]))
    # The velocity field of plain GMR (uniform state weights: the HMM priors are *initial* state
    # probabilities, not mixture weights).
    vel, _ = gmr(model.means, model.covs, np.concatenate([t.pos for t in test]), [0, 1], [2, 3])
    demo_vel = np.concatenate([t.vel for t in test])
    out = {}
    for variant, kwargs in variants.items():
        rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=dt, **kwargs)
        ro = rep.rollout(np.stack([t.pos[0] for t in test]), 150)
        # The reproduction's motion, from its start until it comes to rest, resampled to the
        # demonstrations' 100 samples (its duration need not equal the demonstration's).
        part = [resample(until_rest(x, dx), 100) for x, dx in zip(ro.x, ro.dx)]
        out[variant] = {
            "shape": name, "K": model.n_states,
            "dtw": float(np.median([dtw_distance(p, t.pos) for p, t in zip(part, test)])),
            "floor": floor,
            "final error": float(np.max(np.linalg.norm(ro.x[:, -1], axis=1))),
            "area": float(np.median([swept_error_area(p, t.pos) for p, t in zip(part, test)])),
            "velocity rmse": float(rmse(vel, demo_vel)),
            "direction error": float(direction_error(vel, demo_vel)),
            "finite": bool(np.all(np.isfinite(ro.x))),
        }
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench lasa", description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(_lasa.DEFAULT_PATH), help="folder of the LASA .mat files (read in place)")
    parser.add_argument("--states", type=int, default=12, help="number of states K (0: chosen over 2..12 by the default criterion)")
    parser.add_argument("--shapes", nargs="*", default=None, help="only these shapes")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    try:
        shapes = args.shapes or _lasa.single_pattern_shapes(args.data)
    except (FileNotFoundError, ValueError) as exc:
        print(f"cannot read the LASA data: {exc}")
        return 2
    per_variant: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for name in shapes:
        for variant, row in evaluate_shape(args.data, name, args.states or None, VARIANTS).items():
            per_variant[variant].append(row)
    first = next(iter(VARIANTS))
    summary = []
    for variant, rows in per_variant.items():
        dtw, floor = np.array([r["dtw"] for r in rows]), np.array([r["floor"] for r in rows])
        summary.append({"variant": variant,
                        "failed shapes": int(sum(r["final error"] > FAIL_UNITS or not r["finite"] for r in rows)),
                        "median dtw": float(np.median(dtw)), "median floor": float(np.median(floor)),
                        "dtw / floor": float(np.median(dtw) / np.median(floor)),
                        "median final error": float(np.median([r["final error"] for r in rows])),
                        "median area": float(np.median([r["area"] for r in rows]))})
    report(f"teach-app bench lasa: per shape ({first})", per_variant[first])
    report("teach-app bench lasa: variants", summary, extra={"shapes": len(shapes),
                                                           "states": args.states or f"chosen over 2..12 by {DEFAULT_CRITERION!r}"},
           json_path=args.json)
    return 0
