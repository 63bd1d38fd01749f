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
- a push: 8.5 cm mid-motion on a reaching model (K = 6), final error without and with it;
- person-like drags (:mod:`teach_app.bench._person`, ``--suite person``): every motion family
  made with every kind of drag, 3 to 10 demonstrations replayed through the real recorder at
  20-60 Hz; K chosen by each criterion of :mod:`teach_app.model.selection`; from every
  demonstration's start a reproduction until rest (:func:`teach_app.model.arrival.reproduce_until_rest`,
  at most 3x the longest demonstration). Per family and criterion: the K chosen, the end
  errors (to where the hand stopped), how many came to rest within 2 cm of it, the time to
  select; per case the K that held-out demonstrations prefer (their ``-2 log L`` and their
  reproduction error, :func:`heldout_preference`), and how often K sits at the top of the
  range where neither prefers it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from teach_app.bench import report
from teach_app.bench._synthetic import DT, alternatives, landmark_layout, reaching, two_landmarks
from teach_app.bench import _person
from teach_app.model import HMM, PAPER, Reproducer, TaskFrame, select_n_states
from teach_app.model.arrival import reproduce_until_rest
from teach_app.model.selection import CRITERIA, DEFAULT_CRITERION

#: Controller variants compared (name -> Reproducer keyword arguments).
VARIANTS: dict[str, dict] = {
    "defaults": {},
    "paper": PAPER,
    "defaults without start offset": {"start_offset": False, "emission_weight": 0.03},
    "defaults, frame gain min": {"frame_gain": "min"},
    "defaults without goal attractor": {"goal_attractor": False},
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


#: Sizes of the person-like demonstration sets (each cycles through every kind of drag).
PERSON_SIZES = (3, 5, 10)
#: A reproduction arrived when it came to rest within this of where the hand stopped, m.
ARRIVED = 0.02
CANDIDATES = range(1, 13)


def person_sets(seed: int, families=_person.FAMILIES, sizes=PERSON_SIZES) -> list[dict]:
    """Per family and size, a set of person-like demonstrations (kinds of drag in turn from a
    seeded offset), recorded by the app's recorder, as the frame's training data."""
    rng = np.random.default_rng(seed)
    out = []
    for family in families:
        for n in sizes:
            offset = int(rng.integers(len(_person.DRAG_KINDS)))
            kinds = [_person.DRAG_KINDS[(offset + i) % len(_person.DRAG_KINDS)] for i in range(n)]
            drags = _person.demonstration_set(family, kinds, rng)
            recordings = [_person.record(d) for d in drags]
            demos, _, ends = _person.frame_arrays(recordings, drags, family.orientation)
            out.append({"family": family.name, "n": n, "kinds": kinds, "demos": demos, "ends": ends,
                        "dt": recordings[0].dt})
    return out


def arrivals(model: HMM, demos: list[np.ndarray], ends: list[np.ndarray], dt: float, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """From every demonstration's start, a reproduction until rest: the distance of its end
    to where that demonstration's hand stopped (m, positions only) and whether it came to rest."""
    p = demos[0].shape[1] // 2
    rep = Reproducer(model, pos_dims=list(range(p)), vel_dims=list(range(p, 2 * p)), dt=dt, **kwargs)
    out = reproduce_until_rest(rep, np.stack([d[0, :p] for d in demos]), int(3 * max(len(d) for d in demos)))
    err = np.array([np.linalg.norm(a.rollout.x[-1, :3] - e[:3]) for a, e in zip(out, ends)])
    return err, np.array([a.at_rest for a in out])


#: The held-out criteria whose preferred K tells whether K at the top of the range is supported.
HELDOUT = ("heldout", "heldout-reproduction")
#: Their fits' regularisation: :class:`HMM`'s own default, not the selection's broader
#: :data:`teach_app.model.selection.REG` (under which held-out states generalise better and
#: the held-out likelihood prefers more states: the reference would move with the change it judges).
HELDOUT_REG = 1e-3


def heldout_preference(demos: list[np.ndarray], dt: float) -> dict[str, int]:
    """The K each held-out criterion (:data:`HELDOUT`: the held-out demonstrations' ``-2 log L``,
    and their reproduction error; folds of :func:`teach_app.model._criteria.folds`, one
    demonstration each up to 4) scores best over :data:`CANDIDATES`, fitted with :data:`HELDOUT_REG`."""
    out = {}
    for criterion in HELDOUT:
        scores = select_n_states(demos, CANDIDATES, criterion=criterion, dt=dt, reg=HELDOUT_REG)[1]
        out[criterion] = min(scores, key=scores.get)
    return out


def person_rows(seeds: list[int], criteria: list[str]) -> tuple[list[dict], dict]:
    """Per family and criterion: K chosen, what the held-out criteria prefer (:func:`heldout_preference`,
    per case), end errors, arrivals, time to select (CPU seconds, the machine being shared), and
    how often K = 12 (the top of :data:`CANDIDATES`) was chosen where neither held-out
    criterion has its best at 12 ("without held-out support")."""
    per: dict[tuple[str, str], dict] = {}
    top = max(CANDIDATES)
    for seed in seeds:
        for case in person_sets(seed):
            for criterion in criteria:
                start = time.process_time()
                model, scores = select_n_states(case["demos"], CANDIDATES, criterion=criterion, dt=case["dt"])
                seconds = time.process_time() - start
                err, rest = arrivals(model, case["demos"], case["ends"], case["dt"])
                entry = per.setdefault((case["family"], criterion), {"K": [], "LL": [], "rep": [], "err": [], "ok": [],
                                                                     "seconds": [], "top": 0, "unsupported": 0,
                                                                     "scored": []})
                entry["K"].append(model.n_states)
                entry["scored"].append(len(scores))
                entry["err"] += err.tolist()
                entry["ok"] += ((err < ARRIVED) & rest).tolist()
                entry["seconds"].append(seconds)
            held = heldout_preference(case["demos"], case["dt"])
            for criterion in criteria:
                entry = per[(case["family"], criterion)]
                entry["LL"].append(held["heldout"])
                entry["rep"].append(held["heldout-reproduction"])
                if entry["K"][-1] == top:
                    entry["top"] += 1
                    entry["unsupported"] += int(top not in held.values())
    rows, totals = [], {}
    for (family, criterion), e in per.items():
        err, ok = np.array(e["err"]), np.array(e["ok"])
        rows.append({"family": family, "criterion": criterion, "K chosen": " ".join(map(str, e["K"])),
                     "K scored": " ".join(map(str, e["scored"])),
                     "held-out LL prefers": " ".join(map(str, e["LL"])),
                     "held-out repro. prefers": " ".join(map(str, e["rep"])),
                     f"K = {top} (without held-out support)": f"{e['top']} ({e['unsupported']})",
                     "end error median / max cm": f"{100 * np.median(err):.1f} / {100 * err.max():.1f}",
                     "at rest within 2 cm": f"{int(ok.sum())}/{len(ok)}", "share": float(ok.mean()),
                     "select CPU s median / max": f"{np.median(e['seconds']):.2f} / {max(e['seconds']):.2f}"})
        t = totals.setdefault(criterion, {"ok": 0, "n": 0, "worst family": 1.0, "top": 0, "top_unsupported": 0,
                                          "median K": [], "select CPU s": [], "K scored": 0})
        t["ok"] += int(ok.sum())
        t["n"] += len(ok)
        t["worst family"] = min(t["worst family"], float(ok.mean()))
        t["top"] += e["top"]
        t["top_unsupported"] += e["unsupported"]
        t["median K"] += e["K"]
        t["select CPU s"] += e["seconds"]
        t["K scored"] += sum(e["scored"])
    for t in totals.values():
        t["median K"] = float(np.median(t["median K"]))
        t["select CPU s"] = float(np.median(t["select CPU s"]))
        t["share"] = t["ok"] / max(t["n"], 1)
    return rows, totals


def synthetic_rows() -> list[dict]:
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
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench fidelity", description=__doc__.splitlines()[0])
    parser.add_argument("--suite", choices=("all", "synthetic", "person"), default="all")
    parser.add_argument("--criteria", nargs="*", default=list(CRITERIA), choices=CRITERIA,
                        help="selection criteria compared on the person-like suite")
    parser.add_argument("--seeds", type=int, nargs="*", default=[0, 1], help="seeds of the person-like suite")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    extra: dict = {"layouts": N_LAYOUTS}
    rows: list[dict] = []
    if args.suite in ("all", "synthetic"):
        rows = synthetic_rows()
        if args.suite == "all":
            report("teach-app bench fidelity: generated data", rows)
    if args.suite in ("all", "person"):
        person, totals = person_rows(args.seeds, args.criteria)
        extra.update(person_totals=totals, default_criterion=DEFAULT_CRITERION, seeds=args.seeds,
                     sizes=list(PERSON_SIZES))
        rows = person
    report("teach-app bench fidelity", rows, extra=extra, json_path=args.json)
    return 0
