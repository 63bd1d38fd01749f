"""``teach-app bench learning``: from a submitted session to the delivered models.

8 demonstrations of 2 s at 100 Hz (racket swings to the WAM's ball, a few mm of hand jitter),
fitted by the background :class:`teach_app.learning.Learner`: K by the default criterion
(and by the paper's BIC) over 1..12, and K = 8
fixed; position only (P = 3) and with orientation (P = 6). Time from ``submit`` to
``on_result`` (median and min of the repeats), with the worker already started.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation

from teach_app.bench import report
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


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench learning")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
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

    rows = []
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
