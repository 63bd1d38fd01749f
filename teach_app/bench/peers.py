"""``teach-app bench peers``: our reproduction side by side with movement_primitives' DMP and ProMP.

The same demonstrations go to (a) our default reproduction (``Reproducer`` defaults), (b) the
paper's exact form (``**PAPER``), (c) movement_primitives' DMP (30 weights per dimension, on
the sample-wise mean demonstration, smooth scaling), (d) its ProMP (30 weights per dimension,
conditioned on the start, on the goal when one is set, and on the displaced position after a
push) and (e) our own DMP (``teach_app.model.DMP`` as the page's "Show DMP" builds it).
Tasks (``teach_app.bench._peer_tasks``):

- LASA, the protocol of ``bench lasa`` (26 shapes, K = 12, train on demonstrations 1-4,
  reproduce from the starts of 5-7, 100 samples each; ours runs 150 steps, a time-driven
  primitive its own duration; "failed" ends further than 5 mm from the target);
- pushes of 2, 5 and 10 cm across the path at 30, 45 and 60 % of the reaching motion (K by BIC);
- starts 10-20 cm from the demonstrations' start, at least 5 cm from every demonstration;
- two unlabelled motion alternatives (K by BIC): does the path take its start's variant;
- a moved landmark: pass A, end on B, 10 layouts (ours: one HMM per landmark frame, K = 12;
  the primitives' goal set to B).

Ratios are ours (or the paper's) over the movement_primitives DMP measured in the same run.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from teach_app.bench import _lasa, report
from teach_app.bench._peer_tasks import (PUSH_SIZES, fit_by_bic, lasa_shape, lasa_summary, motion_alternatives,
                                         moved_landmark, outside_starts, pushes)
from teach_app.bench._peers import METHODS, REFERENCE
from teach_app.bench._synthetic import reaching

#: LASA shapes of ``--quick``.
QUICK_SHAPES = ("Angle", "Sshape")


def _value(v: float) -> float | str:
    return "never" if isinstance(v, float) and math.isinf(v) else v


def _row(task: str, measure: str, values: dict[str, float], ratio: bool = True) -> dict:
    """One table row: the measure per method, then ours and the paper's over the reference."""
    row: dict = {"task": task, "measure": measure}
    row.update({m: _value(values[m]) for m in METHODS})
    ref = values[REFERENCE]
    for m in ("ours", "paper"):
        ok = ratio and ref > 0 and math.isfinite(ref) and math.isfinite(values[m])
        row[f"{m} / {REFERENCE}"] = values[m] / ref if ok else ""
    return row


def _pick(results: dict[str, dict], key: str, scale: float | None = None) -> dict[str, float]:
    """``results[method][key]`` per method (times ``scale``; counts stay integers)."""
    return {m: results[m][key] if scale is None else float(results[m][key]) * scale for m in METHODS}


def lasa_rows(data: str, shapes: list[str], n_states: int | None) -> list[dict]:
    per_method: dict[str, list[dict]] = {m: [] for m in METHODS}
    for name in shapes:
        for m, r in lasa_shape(data, name, n_states).items():
            per_method[m].append(r)
    s = lasa_summary(per_method)
    task = f"LASA ({len(shapes)} shapes)"
    rows = [_row(task, "failed shapes (end > 5 mm, own horizon)", _pick(s, "failed"), ratio=False),
            _row(task, "failed shapes after 1.5 durations", _pick(s, "failed at 1.5T"), ratio=False),
            _row(task, "median DTW (mm)", _pick(s, "median dtw", 1.0)),
            _row(task, "median DTW / floor", _pick(s, "dtw / floor", 1.0))]
    ref = [r["dtw"] for r in per_method[REFERENCE]]
    at_most = {m: sum(a["dtw"] <= b for a, b in zip(per_method[m], ref)) for m in METHODS}
    rows.append(_row(task, f"shapes with a DTW at most the {REFERENCE}'s", at_most, ratio=False))
    return rows


def push_rows(demos: list[np.ndarray], model, sizes, n_starts: int | None) -> list[dict]:
    r = pushes(demos, sizes, model=model, n_starts=n_starts)
    n = r["ours"]["cases"]
    rows = [_row("push", "no push: median final error (cm)", _pick(r, "no push: final", 100))]
    for size in sizes:
        key, task = f"{100 * size:g} cm", f"push {100 * size:g} cm ({n} cases)"
        rows += [_row(task, "median final error (cm)", _pick(r, f"{key}: final", 100)),
                 _row(task, "worst final error (cm)", _pick(r, f"{key}: final worst", 100)),
                 _row(task, "median recovery: first within 1 cm of a demo (s)", _pick(r, f"{key}: recovery", 1.0)),
                 _row(task, "never back within 1 cm", _pick(r, f"{key}: never back"), ratio=False),
                 _row(task, "median time until it stays within 1 cm (s)", _pick(r, f"{key}: settled", 1.0)),
                 _row(task, "median extra path length (cm)", _pick(r, f"{key}: extra path", 100), ratio=False)]
    return rows


def synthetic_rows(demos: list[np.ndarray], model, quick: bool) -> list[dict]:
    o = outside_starts(demos, model=model)
    task = f"starts outside ({o['ours']['starts']})"
    rows = [_row(task, "median final error (cm)", _pick(o, "final", 100)),
            _row(task, "worst final error (cm)", _pick(o, "final worst", 100)),
            _row(task, "reached the goal within 2 cm", _pick(o, "reached"), ratio=False),
            _row(task, "median path length / demonstration's", _pick(o, "path / demo", 1.0))]
    a = motion_alternatives(seeds=(0,) if quick else (0, 1))
    task = f"alternatives ({a['ours']['total']} starts)"
    rows += [_row(task, "took the start's variant (its via < 10 cm)", _pick(a, "took"), ratio=False),
             _row(task, "passed its via point within 3 cm", _pick(a, "on via"), ratio=False),
             _row(task, "took neither variant", _pick(a, "neither"), ratio=False),
             _row(task, "median miss of the nearer via point (cm)", _pick(a, "nearer via missed by", 100))]
    lm = moved_landmark(n_layouts=3 if quick else None)
    task = f"moved landmark ({lm['ours']['layouts']} layouts)"
    rows += [_row(task, "worst end distance to B (cm)", _pick(lm, "B worst", 100)),
             _row(task, "ends within 2 cm of B", _pick(lm, "within 2 cm"), ratio=False),
             _row(task, "worst miss of A (cm)", _pick(lm, "A worst", 100))]
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench peers", description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(_lasa.DEFAULT_PATH), help="folder of the LASA .mat files (read in place)")
    parser.add_argument("--states", type=int, default=12, help="LASA: number of states K (0: choose by BIC over 2..12)")
    parser.add_argument("--shapes", nargs="*", default=None, help="LASA: only these shapes")
    parser.add_argument("--quick", action="store_true",
                        help=f"a few cases per task ({', '.join(QUICK_SHAPES)}, 5 cm pushes from one start, one "
                             "alternatives set, 3 layouts)")
    parser.add_argument("--diagnose", action="store_true",
                        help="instead: variants of our reproduction (K, gains, workspace) on LASA and the 5 cm pushes")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    try:
        import movement_primitives  # noqa: F401
    except ImportError:
        print("movement_primitives is not installed: pip install 'teach_app[test]' (it pins the version)")
        return 2
    if args.diagnose:
        return diagnose(args)
    extra: dict = {"reference": REFERENCE}
    rows: list[dict] = []
    try:
        shapes = args.shapes or (list(QUICK_SHAPES) if args.quick else _lasa.single_pattern_shapes(args.data))
        rows += lasa_rows(args.data, shapes, args.states or None)
    except (FileNotFoundError, ValueError) as exc:
        print(f"LASA left out: {exc}")
        extra["lasa"] = f"left out: {exc}"
    reach = reaching(4, seed=11)        # the reaching task of ``bench fidelity``
    reach_model = fit_by_bic(reach)
    rows += push_rows(reach, reach_model, (0.05,) if args.quick else PUSH_SIZES, 1 if args.quick else None)
    rows += synthetic_rows(reach, reach_model, args.quick)
    report("teach-app bench peers", rows, extra=extra, json_path=args.json)
    return 0


def diagnose(args: argparse.Namespace) -> int:
    from teach_app.bench import _peer_diagnosis

    try:
        shapes = args.shapes or (list(QUICK_SHAPES) if args.quick else _lasa.single_pattern_shapes(args.data))
        report("teach-app bench peers --diagnose: LASA", _peer_diagnosis.lasa(args.data, shapes))
    except (FileNotFoundError, ValueError) as exc:
        print(f"LASA left out: {exc}")
    report("teach-app bench peers --diagnose: 5 cm pushes", _peer_diagnosis.pushes(reaching(4, seed=11)),
           json_path=args.json)
    return 0
