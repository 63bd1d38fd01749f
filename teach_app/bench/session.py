"""Benchmark: save/load of a large session and autosave after one new demonstration.

``teach-app bench session [--demos 100] [--samples 2000] [--robot wam] [--repeat 5] [--no-hostile]``

Targets (issue 4): save + load of 100 demonstrations x 2000 samples under 0.5 s; autosave
after one new demonstration under 50 ms. Then (issue 15) the refusal of every hostile file of
:mod:`teach_app.bench._hostile` (virtual, external and linked data, filters and inflating
chunks, huge never-written strings, malformed settings, FIFOs and devices): each a
SessionError naming the field in under 2 s and under 300 MB. The data are smooth synthetic trajectories with the
robot's real effector, landmark and joint names (from robots/<robot>/).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from teach_app import resources
from teach_app.bench import report
from teach_app.poses import quat_multiply
from teach_app.session import (
    ModelRecord, Reproduction, Session, autosave, load_session, robot_joint_names, save_session,
)


def rig_names(robot: str) -> tuple[list[str], list[str]]:
    """(effector names, landmark names) from robots/<robot>/rig.toml."""
    path = resources.ROBOTS_DIR / robot / "rig.toml"
    rig = tomllib.loads(path.read_text()) if path.is_file() else {}
    effectors = list(rig.get("effectors", {})) or ["tool"]
    landmarks = [lm["name"] for lm in rig.get("landmarks", [])] or ["target"]
    return effectors, landmarks


def synthetic_demonstration(rng: np.random.Generator, n_samples: int, effectors: list[str],
                            joints: list[str], landmarks: list[str], dt: float = 0.01) -> dict:
    """Arguments of ``Session.add_demonstration``: smooth random motions, unit quaternions."""
    t = np.arange(n_samples) * dt
    phase = t[:, None] * rng.uniform(0.5, 2.0, size=3) + rng.uniform(0, 2 * np.pi, size=3)
    poses = {}
    for e in effectors:
        pos = rng.uniform(-0.5, 0.5, size=3) + 0.2 * np.sin(phase)
        half = 0.5 * 0.8 * np.sin(phase)  # rotation vector -> quaternion, angle < 1.4 rad
        angle = np.linalg.norm(half, axis=1, keepdims=True)
        quat = np.concatenate([np.cos(angle), np.sin(angle) * half / np.maximum(angle, 1e-12)], axis=1)
        poses[e] = np.concatenate([pos, quat_multiply(quat, [1.0, 0.0, 0.0, 0.0])], axis=1)
    q = {j: 0.5 * np.sin(t * rng.uniform(0.5, 2.0) + rng.uniform(0, 2 * np.pi)) for j in joints}
    lm = {n: np.concatenate([rng.uniform(-0.5, 0.5, size=3), [1.0, 0.0, 0.0, 0.0]]) for n in landmarks}
    return {"t": t, "poses": poses, "joints": q, "landmarks": lm}


def synthetic_session(robot: str = "wam", n_demos: int = 100, n_samples: int = 2000,
                      seed: int = 0) -> Session:
    """A session with ``n_demos`` synthetic demonstrations, one model, one reproduction."""
    rng = np.random.default_rng(seed)
    effectors, landmarks = rig_names(robot)
    joints = list(robot_joint_names(robot) or ())
    session = Session.new(robot)
    for name in landmarks:
        session.set_landmark(name, [0.5, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    for i in range(n_demos):
        session.add_demonstration(**synthetic_demonstration(rng, n_samples, effectors, joints, landmarks),
                                  source="drag" if i % 2 else "script")
    k, d = 6, 7
    a = rng.normal(size=(k, d, d))
    trans = rng.uniform(size=(k, k))
    session.set_model(landmarks[0], ModelRecord(
        np.full(k, 1.0 / k), trans / trans.sum(1, keepdims=True), rng.normal(size=(k, d)),
        a @ a.transpose(0, 2, 1) + np.eye(d), {"n_states": k, "reg": 1e-3}))
    t = np.arange(n_samples) * 0.01
    session.add_reproduction(Reproduction("reproduction 1", t, rng.normal(size=(n_samples, 3)),
                                          {j: np.sin(t) for j in joints}, np.zeros(3),
                                          {"controller": "extended"}))
    session.notes = "synthetic benchmark session"
    return session


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench session", description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=100)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--robot", default="wam")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    parser.add_argument("--no-hostile", action="store_true", help="skip the refusal times of hostile files")
    args = parser.parse_args(argv)

    session = synthetic_session(args.robot, args.demos, args.samples)
    effectors, landmarks = rig_names(args.robot)
    joints = list(robot_joint_names(args.robot) or ())
    rng = np.random.default_rng(1)
    saves, loads, autos = [], [], []
    with tempfile.TemporaryDirectory(prefix="teach_app_bench_") as tmp:
        path = Path(tmp) / "bench.h5"
        save_session(session, path)
        for _ in range(args.repeat):
            start = time.perf_counter()
            save_session(session, path)
            saves.append(time.perf_counter() - start)
            start = time.perf_counter()
            loaded = load_session(path)
            loads.append(time.perf_counter() - start)
            assert len(loaded.demonstrations) == args.demos
        for _ in range(args.repeat):
            session.add_demonstration(**synthetic_demonstration(rng, args.samples, effectors, joints, landmarks))
            start = time.perf_counter()
            kind = autosave(session, path)
            autos.append(time.perf_counter() - start)
            assert kind == "journal", kind
        size = path.stat().st_size
        final = load_session(path)
        assert len(final.demonstrations) == len(session.demonstrations) and final.recovered_from_autosave

    both = [s + l for s, l in zip(saves, loads)]
    rows = [
        {"operation": "save", "best_s": min(saves), "median_s": statistics.median(saves), "target_s": ""},
        {"operation": "load", "best_s": min(loads), "median_s": statistics.median(loads), "target_s": ""},
        {"operation": "save+load", "best_s": min(both), "median_s": statistics.median(both), "target_s": 0.5},
        {"operation": "autosave 1 new demo", "best_s": min(autos), "median_s": statistics.median(autos),
         "target_s": 0.05},
    ]
    extra = {"file_mb": size / 2**20, "save_load_ok": statistics.median(both) < 0.5,
             "autosave_ok": statistics.median(autos) < 0.05}
    if not args.no_hostile:
        from teach_app.bench._hostile import craft, measure_refusals

        with tempfile.TemporaryDirectory(prefix="teach_app_hostile_") as tmp:
            refusals = measure_refusals(craft(Path(tmp)), repeat=args.repeat)
        rows += [{"operation": f"refuse {r['case']}", "best_s": r["best_s"], "median_s": r["median_s"],
                  "target_s": 2.0, "peak_mb": r["peak_mb"], "refused": r["refused"]} for r in refusals]
        extra |= {"refusal_worst_s": max(r["median_s"] for r in refusals),
                  "refusal_worst_mb": max(r["peak_mb"] for r in refusals),
                  "refusals_ok": all(r["refused"] and r["median_s"] < 2.0 and not r["peak_mb"] > 300 for r in refusals)}
    report(f"session: {args.demos} demos x {args.samples} samples ({args.robot})", rows,
           extra=extra, json_path=args.json)
    return 0
