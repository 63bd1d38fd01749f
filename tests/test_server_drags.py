"""A person's hurried drags through the running page: five kinds of drag, the model forms by
itself, and a reproduction from each demonstration's start arrives where that drag stopped."""

from __future__ import annotations

import time

import numpy as np

from teach_app.poses import matrix_to_quat, quat_multiply
from teach_app.testing import HeadlessClient, running_app

GIZMO = "/gizmos/wam/racket"
TURN = 0.5  # rad the racket turns about the vertical during each drag


def _min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u ** 2)


def _stroke(start: np.ndarray, s: np.ndarray, i: int) -> np.ndarray:
    """A curved stroke of about 30 cm at phase ``s``, varied a little per demonstration ``i``."""
    side = np.array([0.0, 0.22 + 0.01 * (i % 3), 0.0])
    lift = np.array([0.03, 0.0, 0.07 + 0.005 * i])
    return start + side * s[:, None] + lift * np.sin(np.pi * s)[:, None]


def _drag(client: HeadlessClient, timed: list[tuple[float, np.ndarray]], release_after: float,
          wxyz0: np.ndarray, turn: float) -> None:
    """Drag the racket's gizmo as a browser would, with updates at the given times (s from the
    drag start; none between them: a still pointer sends nothing) and the release
    ``release_after`` s after the last update; the racket turns from ``wxyz0`` by ``turn`` rad
    about the vertical over the drag (the WAM learns its orientation)."""
    owner = client.nodes[GIZMO].get("owner", "")
    client.send({"type": "TransformControlsDragStartMessage", "name": GIZMO, "owner": owner})
    t0, t_last = time.perf_counter(), timed[-1][0]
    for t, p in timed:
        a = turn * t / t_last
        wxyz = quat_multiply(np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)]), wxyz0)
        time.sleep(max(0.0, t0 + t - time.perf_counter()))
        client.send({"type": "TransformControlsUpdateMessage", "name": GIZMO, "wxyz": tuple(map(float, wxyz)),
                     "position": tuple(map(float, p)), "owner": owner})
    time.sleep(release_after)
    client.send({"type": "TransformControlsDragEndMessage", "name": GIZMO, "owner": owner})


def _kinds(start: np.ndarray, rng: np.random.Generator) -> list[tuple[str, list, float]]:
    """The five kinds of drag: (name, timed updates, release delay)."""
    out = []
    # Released while still moving: a 1.4 s stroke cut at 80 % of its time, let go at once.
    t = np.arange(0.05, 1.4 * 0.8, 0.04)
    s = _min_jerk(t / 1.4) / _min_jerk(np.array([0.8]))[0]
    out.append(("released while moving", list(zip(t, _stroke(start, s, 0)))[:], 0.0))
    # A smooth stop, released a moment later.
    t = np.arange(0.05, 1.2, 0.05)
    out.append(("smooth stop", list(zip(t, _stroke(start, _min_jerk(t / 1.15), 1))), 0.05))
    # Paused halfway: to half the stroke, 0.8 s without an update, then on.
    t1, t2 = np.arange(0.05, 0.65, 0.04), np.arange(1.45, 2.05, 0.04)
    s = np.concatenate([0.5 * _min_jerk(t1 / 0.6), 0.5 + 0.5 * _min_jerk((t2 - 1.45) / 0.6)])
    out.append(("paused halfway", list(zip(np.concatenate([t1, t2]), _stroke(start, s, 2))), 0.03))
    # Jittery 30 Hz updates with a millimetre of noise.
    t = np.cumsum(rng.uniform(0.4, 1.6, 40) / 30.0)
    t = t[t < 1.25]
    p = _stroke(start, _min_jerk(t / 1.2), 3) + rng.normal(0.0, 0.001, (len(t), 3))
    out.append(("jittery 30 Hz", list(zip(t, p)), 0.05))
    # Held still for a second before the release.
    t = np.arange(0.05, 1.2, 0.05)
    out.append(("held still before release", list(zip(t, _stroke(start, _min_jerk(t / 1.15), 4))), 1.0))
    return out


def test_five_hurried_drags_make_a_model_that_reproduces_each_to_rest_where_it_stopped(tmp_path):
    rng = np.random.default_rng(0)
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app, HeadlessClient(app.url) as client:
        assert app.modeling.orientation  # the rig's default: the racket's face is learned too
        home = app.reached["racket"][:3, 3].copy()
        wxyz0 = matrix_to_quat(app.reached["racket"][:3, :3])
        for i, (kind, timed, release) in enumerate(_kinds(home, rng)):
            # Back to the start with recording off, as a person brings the hand there first.
            app.set_record_drags(False)
            app.drag_effector("racket", np.linspace(app.reached["racket"][:3, 3], home, 5), wxyz0, realtime=True)
            app.set_record_drags(True)
            _drag(client, timed, release, wxyz0, TURN)
            client.wait_for(lambda c, n=i: f"/demos/{n}" in c.nodes, 10.0)
        demos = app.session.demonstrations
        assert len(demos) == 5
        # Every demonstration ends at rest where the hand was released.
        for d in demos:
            x = d.poses["racket"][:, :3]
            assert np.linalg.norm(x[-1] - x[-10]) < 1e-3, d.name
        # The model of all five (the last demonstration's node may be drawn before its fit starts).
        names = [d.name for d in demos]
        assert app.modeling.wait(60.0)
        client.wait_for(lambda c: app.modeling.final and "ball" in app.modeling.results
                        and app.modeling.results["ball"].settings.get("demonstrations") == names, 60.0)
        result = app.modeling.results["ball"]
        assert result.ok and result.settings["chosen_by"] != "fixed" and result.n_states < 12
        # The hand stays where the last drag left it, turned: each reproduction starts with the
        # orientation the demonstrations had at its start, not the hand's.
        for d in demos:
            app.reproducing.set_start(d.poses["racket"][0, :3])
            item = app.reproducing.items[app.reproducing.reproduce(play=False)]
            end = d.poses["racket"][-1, :3]
            assert item.settings["at_rest"], (d.name, item.settings["arrival"])
            assert np.linalg.norm(item.positions[-1] - end) < 0.02, (d.name, item.positions[-1], end)
            # It arrives and stops: no standing idle for a second half of the playback.
            assert item.t[-1] < 2.0 * d.t[-1], (item.t[-1], d.t[-1])
