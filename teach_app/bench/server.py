"""``teach-app bench server``: gizmo update -> IK -> joint poses back at a headless client.

For each robot, a :class:`~teach_app.testing.HeadlessClient` drags the effector gizmo over a
loopback websocket, sending each update as soon as the previous one's joint frames arrived
(the browser's own 50 ms throttle aside), and times send -> the client holding the moved
joint frames (the server sends all of them in one websocket message). Server-side cost is what the app's drag worker spends per update (IK, the
robot's frames, the recording), read from the worker's own timer.

"Drag latency during a fit" (WAM, skip with ``--no-fit``): after scripted demonstrations
(8 reaches of 2 s), the same round trip is timed with the learner idle, then while a forced
BIC fit over K = 1..12 runs in the learner's spawn process (every EM iteration run, so it
lasts a few seconds). Only updates sent and answered while that fit was still running count.

Targets: round trip median < 25 ms; server-side cost median < 3 ms; during a fit, the round
trip median within 1.5x of idle.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable

import numpy as np

from teach_app.bench import report

EFFECTORS = {"wam": "racket", "hoap3": "spoon"}
TARGET_ROUND_TRIP_MS = 25.0
TARGET_SERVER_MS = 3.0
TARGET_FIT_RATIO = 1.5
#: Learner options of the background fit: never stop early, so each K runs all iterations.
FIT_HMM_OPTIONS = {"tol": -1e9, "max_iter": 200}
WARMUP = 10


def _path(start: np.ndarray, n: int, radius: float) -> np.ndarray:
    """``(n, 3)`` points on a circle of ``radius`` (m) through ``start``, in the y-z plane."""
    a = np.linspace(0.0, 2 * np.pi, n + 1)[1:]  # Every point differs from the last one.
    return start + radius * np.stack([np.zeros(n), np.sin(a), 1.0 - np.cos(a)], axis=1)


def _round_trips(app, client, robot: str, n_updates: int, radius: float,
                 during: Callable[[], bool] = lambda: True) -> np.ndarray:
    """Round trips (s) of ``n_updates`` gizmo updates after :data:`WARMUP` ones, each sent as
    soon as the previous one's joint frames arrived; only trips with ``during()`` true both at
    send and at arrival count, and the drag stops early once ``during()`` turns false."""
    gizmo = f"/gizmos/{robot}/{EFFECTORS[robot]}"
    frames = [f"{v}" for v in app.scene.robot.frame_names.values()]
    node = client.nodes[gizmo]
    wxyz = tuple(map(float, node["wxyz"]))
    path = _path(np.asarray(node["position"]), n_updates + WARMUP, radius)
    client.send({"type": "TransformControlsDragStartMessage", "name": gizmo, "owner": ""})
    trips = []
    for k, p in enumerate(path):
        before = {f: client.nodes[f]["wxyz"].copy() for f in frames}
        inside = during()
        sent = time.perf_counter()
        client.send({"type": "TransformControlsUpdateMessage", "name": gizmo, "wxyz": wxyz,
                     "position": tuple(map(float, p)), "owner": ""})
        client.wait_for(lambda c: any(not np.array_equal(c._nodes[f]["wxyz"], before[f]) for f in frames),
                        timeout=5.0)
        trip = time.perf_counter() - sent
        if k >= WARMUP and inside and during():  # warm-up: first connections, first IK solves
            trips.append(trip)
        if k >= WARMUP and not during():
            break
        time.sleep(0.01)
    client.send({"type": "TransformControlsDragEndMessage", "name": gizmo, "owner": ""})
    app.wait_idle()
    return np.array(trips)


def measure(robot: str, n_updates: int) -> dict[str, float]:
    from teach_app.testing import HeadlessClient, running_app

    with tempfile.TemporaryDirectory() as sessions, running_app(robot=robot, new=True, sessions_dir=sessions) as app:
        with HeadlessClient(app.url) as client:
            trips = _round_trips(app, client, robot, n_updates, 0.08 if robot == "wam" else 0.03)
        server_ms = np.array(list(app._worker.durations)[WARMUP + 1:-1]) * 1e3  # updates only
    trips_ms = trips * 1e3
    return {"robot": robot, "updates": len(trips_ms),
            "round_trip_median_ms": float(np.median(trips_ms)), "round_trip_p90_ms": float(np.percentile(trips_ms, 90)),
            "server_median_ms": float(np.median(server_ms)), "server_p90_ms": float(np.percentile(server_ms, 90))}


def _reach(p0: np.ndarray, i: int, n: int) -> np.ndarray:
    """``(n, 3)`` gizmo positions of reach ``i``: from near ``p0`` to ``p0 + (5, 25, 5) cm`` with an
    arc up, starting and ending at rest as a hand does."""
    u = np.linspace(0.0, 1.0, n)[:, None]
    s = 3 * u**2 - 2 * u**3
    start = p0 + np.array([0.0, 0.02 * (i - 3.5), 0.01 * (i % 3)])
    end = p0 + np.array([0.05, 0.25, 0.05])
    return start + (end - start) * s + np.sin(np.pi * s) * [0.0, 0.0, 0.06 + 0.005 * i]


def teach(app, n_demos: int, seconds: float) -> None:
    """Record ``n_demos`` reaches of the WAM's racket, ``seconds`` long each, by scripted drags
    (time-stamped at the browser's 50 ms, not waited for); the hand is brought to each start
    with recording off."""
    effector = EFFECTORS["wam"]
    p0 = app.reached[effector][:3, 3].copy()
    for i in range(n_demos):
        path = _reach(p0, i, int(round(seconds / 0.05)) + 1)
        app.set_record_drags(False)
        app.drag_effector(effector, np.linspace(app.reached[effector][:3, 3], path[0], 4))
        app.set_record_drags(True)
        app.drag_effector(effector, path)
    app.set_record_drags(False)  # the measured drags must not add demonstrations (and refits)
    if len(app.session.demonstrations) != n_demos:
        raise RuntimeError(f"expected {n_demos} demonstrations, the session has {len(app.session.demonstrations)}")


def measure_during_fit(n_updates: int, n_demos: int = 8,
                       seconds: float = 2.0) -> tuple[list[dict[str, float]], dict[str, object]]:
    """Two rows (the WAM's round trip with the learner idle, then during a forced BIC fit) and
    the fit's facts: its duration, the measured window and whether the fit outlasted it."""
    from teach_app.testing import HeadlessClient, running_app

    with tempfile.TemporaryDirectory() as sessions, running_app(robot="wam", new=True, sessions_dir=sessions) as app:
        teach(app, n_demos, seconds)
        modeling = app.modeling
        if not modeling.wait(60.0):
            raise RuntimeError("the automatic fit after teaching did not finish within 60 s")
        learner = modeling._learner
        with HeadlessClient(app.url) as client:
            if learner.busy:
                raise RuntimeError("the learner is busy before the idle measurement")
            idle = _round_trips(app, client, "wam", n_updates, 0.08, during=lambda: not learner.busy)
            modeling.hmm_options = dict(FIT_HMM_OPTIONS)
            modeling.set_k(by_bic=True)
            started = time.perf_counter()
            job = modeling.fit(force=True)
            # The worker has picked the job up once it reports progress of this job.
            client.wait_for(lambda c: modeling.progress is not None and "K" in modeling.progress, 10.0)
            first = dict(modeling.progress)
            window_start = time.perf_counter()
            busy = _round_trips(app, client, "wam", n_updates, 0.08,
                                during=lambda: learner.busy and modeling._job == job)
            window_end = time.perf_counter()
            last = dict(modeling.progress or {})
            covered = learner.busy  # the fit was still running after the last update counted
            if not modeling.wait(120.0):
                raise RuntimeError("the forced fit did not finish within 120 s")
            fit_s = time.perf_counter() - started
        result = modeling.results["ball"]
        modeling.hmm_options = {}
    rows = []
    for name, trips in (("wam idle", idle), ("wam during fit", busy)):
        ms = trips * 1e3
        rows.append({"robot": name, "updates": len(ms),
                     "round_trip_median_ms": float(np.median(ms)) if len(ms) else float("nan"),
                     "round_trip_p90_ms": float(np.percentile(ms, 90)) if len(ms) else float("nan")})
    info = {"fit_s": fit_s, "fit_worker_s": float(result.settings["seconds"]), "fit_window_s": window_end - window_start,
            "fit_covered_window": bool(covered), "fit_k_chosen": int(result.n_states),
            "fit_progress_first": f"K={first.get('K')} it={first.get('iteration')}",
            "fit_progress_last": f"K={last.get('K')} it={last.get('iteration')}",
            "fit_demos": f"{n_demos} x {seconds:g} s", "fit_hmm": FIT_HMM_OPTIONS}
    return rows, info


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench server", description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200, help="gizmo updates per robot (default 200)")
    parser.add_argument("--robots", nargs="+", default=list(EFFECTORS), choices=list(EFFECTORS))
    parser.add_argument("--fit-updates", type=int, default=150,
                        help="gizmo updates idle and during the fit (default 150)")
    parser.add_argument("--no-fit", action="store_true", help="skip the drag latency during a fit")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    rows = [measure(robot, args.updates) for robot in args.robots]
    ok = all(r["round_trip_median_ms"] < TARGET_ROUND_TRIP_MS and r["server_median_ms"] < TARGET_SERVER_MS for r in rows)
    extra = {"target_round_trip_median_ms": TARGET_ROUND_TRIP_MS, "target_server_median_ms": TARGET_SERVER_MS}
    if not args.no_fit:
        fit_rows, info = measure_during_fit(args.fit_updates)
        ratio = fit_rows[1]["round_trip_median_ms"] / fit_rows[0]["round_trip_median_ms"]
        fit_ok = bool(ratio <= TARGET_FIT_RATIO and info["fit_covered_window"] and info["fit_window_s"] >= 1.0)
        rows += fit_rows
        extra.update({"fit_latency_ratio": ratio, "target_fit_latency_ratio": TARGET_FIT_RATIO, **info})
        ok = ok and fit_ok
    extra["targets_met"] = ok
    report("server: gizmo update -> IK -> joint poses at a headless client (loopback)", rows,
           extra=extra, json_path=args.json)
    return 0
