"""``teach-app bench server``: gizmo update -> IK -> joint poses back at a headless client.

For each robot, a :class:`~teach_app.testing.HeadlessClient` drags the effector gizmo over a
loopback websocket, sending each update as soon as the previous one's joint frames arrived
(the browser's own 50 ms throttle aside), and times send -> the client holding the moved
joint frames (the server sends all of them in one websocket message). Server-side cost is what the app's drag worker spends per update (IK, the
robot's frames, the recording), read from the worker's own timer.

Targets: round trip median < 25 ms; server-side cost median < 3 ms.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from teach_app.bench import report

EFFECTORS = {"wam": "racket", "hoap3": "spoon"}
TARGET_ROUND_TRIP_MS = 25.0
TARGET_SERVER_MS = 3.0


def _path(start: np.ndarray, n: int, radius: float) -> np.ndarray:
    """``(n, 3)`` points on a circle of ``radius`` (m) through ``start``, in the y-z plane."""
    a = np.linspace(0.0, 2 * np.pi, n + 1)[1:]  # Every point differs from the last one.
    return start + radius * np.stack([np.zeros(n), np.sin(a), 1.0 - np.cos(a)], axis=1)


def measure(robot: str, n_updates: int) -> dict[str, float]:
    from teach_app.testing import HeadlessClient, running_app

    with tempfile.TemporaryDirectory() as sessions, running_app(robot=robot, new=True, sessions_dir=sessions) as app:
        gizmo = f"/gizmos/{robot}/{EFFECTORS[robot]}"
        frames = [f"{v}" for v in app.scene.robot.frame_names.values()]
        with HeadlessClient(app.url) as client:
            node = client.nodes[gizmo]
            wxyz = tuple(map(float, node["wxyz"]))
            path = _path(np.asarray(node["position"]), n_updates + 10, 0.08 if robot == "wam" else 0.03)
            client.send({"type": "TransformControlsDragStartMessage", "name": gizmo, "owner": ""})
            trips = []
            for k, p in enumerate(path):
                before = {f: client.nodes[f]["wxyz"].copy() for f in frames}
                sent = time.perf_counter()
                client.send({"type": "TransformControlsUpdateMessage", "name": gizmo, "wxyz": wxyz,
                             "position": tuple(map(float, p)), "owner": ""})
                client.wait_for(lambda c: any(not np.array_equal(c._nodes[f]["wxyz"], before[f]) for f in frames),
                                timeout=5.0)
                if k >= 10:  # warm-up: first connections, first IK solves
                    trips.append(time.perf_counter() - sent)
                time.sleep(0.01)
            client.send({"type": "TransformControlsDragEndMessage", "name": gizmo, "owner": ""})
            app.wait_idle()
        server_ms = np.array(list(app._worker.durations)[11:-1]) * 1e3  # updates only
    trips_ms = np.array(trips) * 1e3
    return {"robot": robot, "updates": len(trips_ms),
            "round_trip_median_ms": float(np.median(trips_ms)), "round_trip_p90_ms": float(np.percentile(trips_ms, 90)),
            "server_median_ms": float(np.median(server_ms)), "server_p90_ms": float(np.percentile(server_ms, 90))}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench server", description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200, help="gizmo updates per robot (default 200)")
    parser.add_argument("--robots", nargs="+", default=list(EFFECTORS), choices=list(EFFECTORS))
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    rows = [measure(robot, args.updates) for robot in args.robots]
    ok = all(r["round_trip_median_ms"] < TARGET_ROUND_TRIP_MS and r["server_median_ms"] < TARGET_SERVER_MS for r in rows)
    report("server: gizmo update -> IK -> joint poses at a headless client (loopback)", rows,
           extra={"target_round_trip_median_ms": TARGET_ROUND_TRIP_MS, "target_server_median_ms": TARGET_SERVER_MS,
                  "targets_met": ok}, json_path=args.json)
    return 0
