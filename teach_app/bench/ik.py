"""``teach-app bench ik``: IK and FK speed of the rigs, as used on every gizmo update.

A gizmo update is one ``Rig.solve`` from the previous solution towards a target that moved a
little: here the effector target runs round a 5 cm circle in 40 updates (about 8 mm per
update, a brisk drag at 20 Hz), the WAM racket's normal swinging by up to 10 degrees; HOAP-3's
hands run round 3 cm circles (5 mm per update), both at once or the spoon alone.
Targets: WAM < 0.2 ms, both HOAP-3 arms < 0.5 ms, FK for display < 0.3 ms; random reachable
targets (FK of random joint angles within the limits) solved one after the other with the
default arguments: at least 196 of 200 within 1 mm per robot ("median ms" is then the mean per
target). Also from the ready pose with no restart seeds and with 8.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from teach_app.bench import report
from teach_app.robot import Rig, load_rig
from teach_app.robot.config import pose_matrix

TARGETS_MS = {"wam solve (position + normal)": 0.2, "hoap3 solve (both arms)": 0.5,
              "wam fk": 0.3, "hoap3 fk": 0.3}


def _circle(k: int, n: int, radius: float = 0.05, side: float = 1.0) -> np.ndarray:
    """Point ``k`` of ``n`` on a circle through the start, in the y-z plane, towards ``side`` y."""
    a = 2 * np.pi * k / n
    return radius * np.array([0.0, side * (1.0 - np.cos(a)), np.sin(a)])


def _time_calls(fn: Callable[[int], object], n: int, repeat: int) -> tuple[np.ndarray, list[object]]:
    """Per-call wall times (s) of ``fn(k)`` for k in 0..n-1, ``repeat`` rounds after a warm-up."""
    fn(0)
    times, outs = [], []
    for _ in range(repeat):
        for k in range(n):
            t0 = time.perf_counter()
            outs.append(fn(k))
            times.append(time.perf_counter() - t0)
    return np.array(times), outs


def _row(name: str, times: np.ndarray, extra: dict[str, object]) -> dict[str, object]:
    median = float(np.median(times)) * 1e3
    row: dict[str, object] = {"measure": name, "median ms": median, "p95 ms": float(np.percentile(times, 95)) * 1e3,
                              "min ms": float(times.min()) * 1e3}
    row.update(extra)
    if name in TARGETS_MS:
        row["target ms"] = TARGETS_MS[name]
        row["met"] = median < TARGETS_MS[name]
    return row


def _gizmo_rows(wam: Rig, hoap3: Rig, n: int, repeat: int) -> list[dict[str, object]]:
    rows = []
    wam.reset()
    start = wam.fk()["racket"]

    def wam_step(k: int, mode: str | None = None):
        target = start.copy()
        target[:3, 3] += _circle(k, n)
        target[:3, :3] = start[:3, :3] @ pose_matrix(rpy=(0.0, np.radians(10) * np.sin(2 * np.pi * k / n), 0.0))[:3, :3]
        return wam.solve({"racket": target}, mode=mode)

    for label, mode in (("wam solve (position + normal)", None), ("wam solve (6-D pose)", "pose")):
        wam.reset()
        times, outs = _time_calls(lambda k: wam_step(k, mode), n, repeat)
        rows.append(_row(label, times, {"iterations": float(np.mean([o.iterations for o in outs])),
                                        "max error mm": max(o.max_error for o in outs) * 1e3}))
    hoap3.reset()
    ready = hoap3.fk()
    for label, names in (("hoap3 solve (both arms)", ("spoon", "l_hand")), ("hoap3 solve (spoon)", ("spoon",))):
        hoap3.reset()
        times, outs = _time_calls(
            # 3 cm circles towards the body: HOAP-3 is 0.6 m tall and its spoon reaches 0.27-0.40 m.
            lambda k: hoap3.solve({e: ready[e][:3, 3] + _circle(k, n, 0.03, 1.0 if e == "spoon" else -1.0)
                                   for e in names}),
            n, repeat)
        rows.append(_row(label, times, {"iterations": float(np.mean([o.iterations for o in outs])),
                                        "max error mm": max(o.max_error for o in outs) * 1e3}))
    for rig in (wam, hoap3):
        rng = np.random.default_rng(0)
        qs = [rig.q_dict(rig.q_array(rig.ready_q) + rng.uniform(-0.3, 0.3, len(rig.joint_names))) for _ in range(n)]
        times, _ = _time_calls(lambda k: rig.fk(qs[k]), n, repeat)
        rows.append(_row(f"{rig.name} fk", times, {}))
    return rows


#: Of 200 random reachable targets, ``Rig.solve`` with its default arguments must meet this
#: many within 1 mm (issue 16), for each robot.
REACHED_TARGET = 196 / 200


def random_reachable_targets(rig: Rig, effector: str, samples: int, seed: int = 1) -> list[np.ndarray]:
    """FK of ``samples`` random joint configurations within the limits: ``(4, 4)`` poses for an
    effector with an orientation mode, ``(3,)`` positions for a position effector."""
    rng = np.random.default_rng(seed)
    lo = np.array([rig.joint_limits[j][0] for j in rig.joint_names])
    hi = np.array([rig.joint_limits[j][1] for j in rig.joint_names])
    targets = []
    for _ in range(samples):
        T = rig.fk(rig.q_dict(rng.uniform(lo, hi)))[effector]
        targets.append(T if rig.effector_specs[effector].mode != "position" else T[:3, 3])
    return targets


def _cold_start_rows(rig: Rig, effector: str, samples: int) -> list[dict[str, object]]:
    """Random reachable targets solved one after the other with the default arguments (each
    from the previous solution: a jump of the gizmo, a far start), and from the ready pose with
    no seeds and with 8."""
    targets = random_reachable_targets(rig, effector, samples)
    runs = (("defaults", {}), ("from ready, restarts=0", {"q0": rig.ready_q, "restarts": 0}),
            ("from ready, restarts=8", {"q0": rig.ready_q, "restarts": 8}))
    rows = []
    for label, kwargs in runs:
        rig.reset()
        t0 = time.perf_counter()
        errors = np.array([rig.solve({effector: t}, **kwargs).errors[effector] for t in targets])
        elapsed = (time.perf_counter() - t0) / samples
        row: dict[str, object] = {"measure": f"{rig.name} random targets, {label}", "median ms": elapsed * 1e3,
                                  "reached < 1 mm": float(np.mean(errors < 1e-3)),
                                  "max error mm": float(errors.max() * 1e3)}
        if label == "defaults":
            row["target reached"] = REACHED_TARGET
            row["met"] = row["reached < 1 mm"] >= REACHED_TARGET
        rows.append(row)
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench ik", description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=40, help="gizmo updates per circle (default 40)")
    parser.add_argument("--repeat", type=int, default=10, help="circles per measure (default 10)")
    parser.add_argument("--samples", type=int, default=200, help="cold-start targets per robot (default 200)")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    wam, hoap3 = load_rig("wam"), load_rig("hoap3")
    load_ms = (time.perf_counter() - t0) / 2 * 1e3
    rows = _gizmo_rows(wam, hoap3, args.updates, args.repeat)
    rows += _cold_start_rows(wam, "racket", args.samples) + _cold_start_rows(hoap3, "spoon", args.samples)
    met = all(r["met"] for r in rows if "met" in r)
    report("ik: gizmo-update IK, display FK, random-target accuracy", rows,
           extra={"load_rig ms": load_ms, "all targets met": met}, json_path=args.json)
    return 0
