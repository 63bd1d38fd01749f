"""``teach-app bench fidelity``: reproductions on generated data, paper's form against the defaults.

Data from :mod:`teach_app.bench._synthetic` (2-D, dt = 0.01 s, metres):

- two landmarks: 6 demonstrations pass landmark A and end on landmark B, both moved between
  demonstrations; one HMM per landmark frame (K = 12 and K = 8); reproductions with both
  landmarks at new poses: the distance by which the path misses A, and the end's distance to B.
  Layouts *within the demonstrated range* (every landmark's position and angle inside the
  demonstrations' per-axis range: the issue's goal, < 2 cm for both) are drawn until there are
  10; the first 10 layouts drawn from the demonstrations' own distribution (some outside that
  range: extrapolation) are reported too;
- motion alternatives: two unlabeled variants from two start regions, K by BIC; starts near
  each region, counted when they pass their variant's via point within 3 cm;
- a push: 8.5 cm mid-motion on a reaching model (K = 6), final error without and with it.
"""

from __future__ import annotations

import argparse

import numpy as np

from teach_app.bench import report
from teach_app.bench._synthetic import DT, alternatives, landmark_layout, reaching, two_landmarks
from teach_app.model import HMM, PAPER, Reproducer, TaskFrame, select_n_states

#: Controller variants compared (name -> Reproducer keyword arguments).
VARIANTS: dict[str, dict] = {
    "defaults": {},
    "paper": PAPER,
    "defaults without start offset": {"start_offset": False, "emission_weight": 0.03},
    "defaults, frame gain min": {"frame_gain": "min"},
}
N_LAYOUTS = 10


def _angle(r: np.ndarray) -> float:
    return float(np.arctan2(r[1, 0], r[0, 0]))


def _inside(layout: dict, lo: dict, hi: dict) -> bool:
    for name, (origin, rot) in layout.items():
        v = np.append(origin, _angle(rot))
        if np.any(v < lo[name]) or np.any(v > hi[name]):
            return False
    return True


def landmark_cases(seed: int = 5) -> tuple[dict, list[tuple[dict, np.ndarray]], list[tuple[dict, np.ndarray]]]:
    """Models per K, the layouts (with start points) within the demonstrated range, and the
    first layouts drawn from the demonstrations' distribution."""
    data = two_landmarks(6, seed=0)
    per_frame = {n: data.in_frame(n) for n in "AB"}
    models = {k: {n: HMM(k).fit(d) for n, d in per_frame.items()} for k in (12, 8)}
    shown = {n: np.array([np.append(p[n][0], _angle(p[n][1])) for p in data.poses]) for n in "AB"}
    lo, hi = {n: v.min(0) for n, v in shown.items()}, {n: v.max(0) for n, v in shown.items()}
    rng = np.random.default_rng(seed)
    drawn = [(landmark_layout(rng), rng.normal(0, 0.02, 2)) for _ in range(N_LAYOUTS)]
    inside = [case for case in drawn if _inside(case[0], lo, hi)]
    for _ in range(1000 * N_LAYOUTS):
        if len(inside) >= N_LAYOUTS:
            break
        case = (landmark_layout(rng), rng.normal(0, 0.02, 2))
        if _inside(case[0], lo, hi):
            inside.append(case)
    if len(inside) < N_LAYOUTS:
        raise RuntimeError(f"fewer than {N_LAYOUTS} of {1000 * N_LAYOUTS} layouts fell within the demonstrated range")
    return models, inside[:N_LAYOUTS], drawn


def landmark_errors(models: dict, cases: list, kwargs: dict, n_steps: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Per layout: how far the path passes from A, and how far it ends from B (m)."""
    to_a, to_b = [], []
    for layout, x0 in cases:
        rep = Reproducer(models, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT,
                         frames={n: TaskFrame(*layout[n]) for n in "AB"}, **kwargs)
        x = rep.rollout(x0, n_steps).x
        to_a.append(np.linalg.norm(x - layout["A"][0], axis=1).min())
        to_b.append(np.linalg.norm(x[-1] - layout["B"][0]))
    return np.array(to_a), np.array(to_b)


def alternative_passes(cases: list, kwargs: dict) -> tuple[int, int]:
    ok = total = 0
    for data, model in cases:
        rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, **kwargs)
        rng = np.random.default_rng(3)
        for variant in (0, 1):
            x = rep.rollout(data.starts[variant] + rng.normal(0, 0.01, (8, 2)), 300).x
            ok += int(np.sum(np.linalg.norm(x - data.vias[variant], axis=2).min(1) < 0.03))
            total += 8
    return ok, total


def push_errors(demos: list[np.ndarray], model: HMM, kwargs: dict) -> tuple[float, float]:
    goal = np.mean([d[-1, :2] for d in demos], 0)
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, **kwargs)
    x0 = demos[0][0, :2]
    clean = rep.rollout(x0, 300).x[-1]
    pushed = rep.rollout(x0, 300, perturb={100: np.array([0.06, -0.06])}).x[-1]
    return float(np.linalg.norm(clean - goal)), float(np.linalg.norm(pushed - goal))


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench fidelity", description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    models, inside, drawn = landmark_cases()
    alts = [alternatives(4, seed=s) for s in (0, 1)]
    alt_cases = [(a, select_n_states(a.demos, range(2, 13))[0]) for a in alts]
    reach = reaching(4, seed=11)
    reach_model = HMM(6).fit(reach)
    rows = []
    for variant, kwargs in VARIANTS.items():
        row: dict = {"variant": variant}
        for k in (12, 8):
            for label, cases in (("in range", inside), ("drawn", drawn)):
                a, b = landmark_errors(models[k], cases, kwargs)
                row[f"K={k} {label}: A worst cm"] = 100 * a.max()
                row[f"K={k} {label}: B worst cm"] = 100 * b.max()
                if label == "in range":
                    row[f"K={k} in range: both < 2 cm"] = f"{int(np.sum((a < 0.02) & (b < 0.02)))}/{len(a)}"
        ok, total = alternative_passes(alt_cases, kwargs)
        row["alternatives via < 3 cm"] = f"{ok}/{total}"
        clean, pushed = push_errors(reach, reach_model, kwargs)
        row["push: final error clean / pushed cm"] = f"{100 * clean:.2f} / {100 * pushed:.2f}"
        rows.append(row)
    report("teach-app bench fidelity", rows, extra={"layouts": N_LAYOUTS}, json_path=args.json)
    return 0
