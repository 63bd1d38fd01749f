"""``teach-app bench learning``: from a submitted session to the delivered models.

8 demonstrations of 2 s at 100 Hz (racket swings to the WAM's ball, a few mm of hand jitter),
fitted by the background :class:`teach_app.learning.Learner`: K by the default criterion
(and by the paper's BIC) over 1..12, and K = 8
fixed; position only (P = 3) and with orientation (P = 6). Time from ``submit`` to
``on_result`` (median and min of the repeats), with the worker already started.

"Demonstration end -> final model": as the page teaches. 7 person-like drags of about 2 s
(:mod:`teach_app.bench._person`: strokes to the ball, every kind of drag, replayed through the
real recorder, so they end at rest) are fitted; then the eighth demonstration is added and the
session submitted as the page does when a demonstration ends (K by the default criterion, the
shown model's K as the preview), and the time to the final result is measured (``--demos``
sets the number of demonstrations after the last one), position only and with the hand's
orientation (the WAM page's default). The sweep in
the worker alone and with its helper process (:data:`teach_app.learning.worker.SWEEP_PROCESSES`)
are measured in turns in one run (two learners), so that the machine's load hits both alike.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation

from teach_app.bench import _person, report
from teach_app.learning import Learner
from teach_app.model.selection import DEFAULT_CRITERION
from teach_app.session import Session

BALL = np.array([0.6, -0.3, 1.0, 1.0, 0.0, 0.0, 0.0])


def swings(n_demos: int = 8, duration: float = 2.0, dt: float = 0.01, jitter: float = 0.002,
           seed: int = 0) -> Session:
    """A WAM session of racket swings ending at the ball, with hand jitter (metres)."""
    rng = np.random.default_rng(seed)
    session = Session.new("wam")
    n = int(round(duration / dt)) + 1
    u = np.linspace(0.0, 1.0, n)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    for _ in range(n_demos):
        start = np.array([0.35, 0.10, 0.90]) + 0.03 * rng.normal(size=3)
        end = BALL[:3] + 0.01 * rng.normal(size=3)
        x = start + (end - start) * s[:, None] + np.outer(np.sin(np.pi * s), [0.0, 0.0, 0.12 + 0.02 * rng.normal()])
        # Jitter as a drag gives it: smooth over ~0.1 s, not white.
        noise = np.cumsum(rng.normal(size=(n, 3)), 0)
        noise -= np.linspace(0, 1, n)[:, None] * noise[-1]
        x += jitter * noise / np.abs(noise).max()
        q = Rotation.from_euler("zy", np.stack([-0.5 + 0.8 * s, 0.2 * np.sin(np.pi * s)], 1)).as_quat(scalar_first=True)
        session.add_demonstration(np.arange(n) * dt, {"racket": np.hstack([x, q])}, {}, {"ball": BALL})
    return session


def dragged(n_demos: int = 8, seed: int = 0) -> Session:
    """A WAM session of ``n_demos`` person-like drags of a stroke to the ball, about 2 s each
    with the rest the recorder keeps (every kind of drag in turn), recorded by the app's
    recorder (metres)."""
    rng = np.random.default_rng(seed)
    family = _person.Family("strokes to the ball", "stroke", duration=(1.5, 1.8))
    kinds = [_person.DRAG_KINDS[i % len(_person.DRAG_KINDS)] for i in range(n_demos)]
    session = Session.new("wam")
    for drag in _person.demonstration_set(family, kinds, rng):
        recording = _person.record(drag)
        poses = recording.poses["hand"].copy()
        poses[:, :3] += BALL[:3] - drag.end_pose[:3]  # the stroke ends at the ball
        session.add_demonstration(recording.t, {"racket": poses}, {}, {"ball": BALL})
    return session


def _prefix(session: Session, n: int) -> Session:
    """A session of the first ``n`` demonstrations of ``session``."""
    out = Session.new(session.robot)
    for d in session.demonstrations[:n]:
        out.add_demonstration(d.t, d.poses, d.joints, d.landmarks)
    return out


def demonstration_end_rows(repeat: int, n_demos: int = 8, processes: tuple[int, ...] = (1, 2)) -> list[dict]:
    """Per number of sweep processes, position only and with the hand's orientation (the WAM
    page's default): the times from submitting the session whose last demonstration (of
    ``n_demos``) has just ended (the shown model's K, that of the others, as the preview) to the
    final result, measured in turns."""
    full = dragged(n_demos)
    before, after = _prefix(full, n_demos - 1), full
    cases = [(p, turned) for turned in (False, True) for p in processes]
    times: dict[tuple, list[float]] = {c: [] for c in cases}
    previews: dict[tuple, list[float]] = {c: [] for c in cases}
    chosen: dict[tuple, tuple] = {}
    learners: dict[int, Learner] = {}
    events: dict[int, dict] = {}

    def hooks(p: int) -> dict:
        state = events.setdefault(p, {"done": threading.Event(), "final": None, "preview": None})

        def on_result(job: int, results: dict) -> None:
            now = time.perf_counter()
            if next(iter(results.values())).provisional:
                state["preview"] = now
                return
            state["final"] = (now, results)
            state["done"].set()
        return {"on_result": on_result}

    def fit(p: int, session: Session, settings: dict) -> tuple[float, float | None, dict]:
        state = events[p]
        state["done"].clear()
        state["preview"] = None
        t0 = time.perf_counter()
        learners[p].submit(session, settings)
        if not state["done"].wait(120):
            raise RuntimeError("the learner gave no result within 120 s")
        now, results = state["final"]
        return now - t0, None if state["preview"] is None else state["preview"] - t0, results

    try:
        for p in processes:
            learners[p] = Learner(sweep_processes=p, **hooks(p))
            learners[p].ping()
        time.sleep(2.0)  # the helpers warm up (spawn, imports)
        for _ in range(repeat):
            for p, turned in cases:
                _, _, results = fit(p, before, {"orientation": turned})
                shown = results["ball"].n_states
                seconds, preview, results = fit(p, after, {"preview_states": shown, "orientation": turned})
                times[(p, turned)].append(seconds)
                if preview is not None:
                    previews[(p, turned)].append(preview)
                r = results["ball"]
                chosen[(p, turned)] = (shown, r.n_states, len(r.bic))
    finally:
        for learner in learners.values():
            learner.shutdown()
    rows = []
    for p, turned in cases:
        shown, k, scored = chosen[(p, turned)]
        what = "with the hand's orientation (P = 6)" if turned else "position (P = 3)"
        rows.append({"fit": f"demonstration end -> final model, drag {n_demos} of {n_demos} (~2 s each), {what}, "
                            f"{p} sweep process{'es' if p > 1 else ''}",
                     "K": k, "K before": shown, "K scored": scored,
                     "first model s (median)": statistics.median(previews[(p, turned)]) if previews[(p, turned)] else None,
                     "final s (median)": statistics.median(times[(p, turned)]), "final s (min)": min(times[(p, turned)]),
                     "final s (max)": max(times[(p, turned)]), "target s": 0.5,
                     "final in time": statistics.median(times[(p, turned)]) <= 0.5})
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench learning")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", default=None)
    parser.add_argument("--demos", type=int, default=8,
                        help="demonstration end: the number of demonstrations once the last has ended")
    parser.add_argument("--only", choices=("all", "demonstration-end"), default="all",
                        help="demonstration-end: only the demonstration end -> final model rows")
    args = parser.parse_args(argv)
    if args.only == "demonstration-end":
        rows = demonstration_end_rows(args.repeat, args.demos)
        report("learning: demonstration end -> final model", rows, json_path=args.json)
        return 0
    session = swings()
    done = threading.Event()
    delivered: dict[int, tuple[float, dict]] = {}
    previews: dict[int, float] = {}

    def on_result(job: int, results: dict) -> None:
        if next(iter(results.values())).provisional:
            previews[job] = time.perf_counter()
            return
        delivered[job] = (time.perf_counter(), results)
        done.set()

    rows = demonstration_end_rows(args.repeat, args.demos)
    start = time.perf_counter()
    with Learner(on_result=on_result) as learner:
        learner.ping()
        startup = time.perf_counter() - start
        for label, settings in ((f"{DEFAULT_CRITERION} 1..12, P=3", {}), ("K=8, P=3", {"n_states": 8}),
                                (f"{DEFAULT_CRITERION} 1..12, P=6", {"orientation": True}),
                                ("K=8, P=6", {"n_states": 8, "orientation": True}),
                                (f"{DEFAULT_CRITERION} 1..12 + K=8 preview, P=3", {"preview_states": 8}),
                                (f"{DEFAULT_CRITERION} 1..12 + K=8 preview, P=6", {"preview_states": 8, "orientation": True}),
                                ("paper's BIC 1..12, P=3", {"criterion": "bic"}),
                                ("paper's BIC 1..12, P=6", {"criterion": "bic", "orientation": True})):
            times, first = [], []
            for _ in range(args.repeat):
                done.clear()
                t0 = time.perf_counter()
                job = learner.submit(session, settings)
                done.wait(120)
                times.append(delivered[job][0] - t0)
                first.append(previews.get(job, delivered[job][0]) - t0)
            result = delivered[job][1]["ball"]
            rows.append({"fit": label, "K": result.n_states, "K scored": len(result.bic),
                         "EM iterations": result.settings.get("n_iter"),
                         "first model s (median)": statistics.median(first),
                         "final s (median)": statistics.median(times), "final s (min)": min(times),
                         "target s": 0.5, "first model in time": statistics.median(first) < 0.5})
        # A large session: 100 demonstrations of 3 s, K by the default criterion (and BIC).
        big = swings(100, duration=3.0, seed=1)
        for label, settings in ((f"100 x 3 s, {DEFAULT_CRITERION} 1..12, P=3", {}),
                                ("100 x 3 s, paper's BIC 1..12, P=3", {"criterion": "bic"})):
            done.clear()
            t0 = time.perf_counter()
            job = learner.submit(big, settings)
            done.wait(300)
            result = delivered[job][1]["ball"]
            rows.append({"fit": label, "K": result.n_states, "K scored": len(result.bic),
                         "EM iterations": result.settings.get("n_iter"), "final s (median)": delivered[job][0] - t0,
                         "target s": 5.0})
    report("learning: submit -> models delivered (8 demos x 2 s at 100 Hz; and 100 x 3 s)", rows,
           extra={"worker start-up s": startup}, json_path=args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(__import__("sys").argv[1:]))
