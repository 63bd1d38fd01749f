"""Reproductions from the start gizmo, played on the WAM, pushed while they play."""

from __future__ import annotations

import csv
import io
import re

import numpy as np
import pytest

from test_server_model import teach
from teach_app.kinematics import load_rig
from teach_app.learning.landmark_models import tp_model
from teach_app.model import TaskFrame
from teach_app.poses import matrix_to_pose, pose_to_matrix
from teach_app.server.reproducing import SPEED_RANGE, export_name
from teach_app.testing import HeadlessClient, running_app

START = "/gizmos/start"
GIZMO = "/gizmos/wam/racket"


@pytest.fixture(scope="module")
def taught(tmp_path_factory):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path_factory.mktemp("playback")) as app:
        # The rig's defaults: the WAM learns the racket's orientation too (P = 6).
        assert app.modeling.orientation
        teach(app, turn=0.5)  # the racket turns as it reaches (used once the orientation is learned)
        assert app.modeling.wait(30.0) and app.modeling.results["ball"].ok
        yield app


def _ends(app) -> np.ndarray:
    return np.array([d.poses["racket"][-1, :3] for d in app.session.enabled_demonstrations()])


def _starts(app) -> np.ndarray:
    return np.array([d.poses["racket"][0, :3] for d in app.session.enabled_demonstrations()])


def _reproduce_from_gizmo(app, client: HeadlessClient, target: np.ndarray) -> int:
    """Drag the start gizmo to ``target``, click Reproduce; the new reproduction's index."""
    n = len(app.reproducing.items)
    client.drag(START, np.linspace(client.nodes[START]["position"], target, 6))
    client.wait_for(lambda c: np.allclose(app.reproducing.start, target, atol=1e-9), 5.0)
    client.click("Reproduce")
    client.wait_for(lambda c: f"/reproductions/{n}" in c.nodes, 10.0)
    return n


def test_reproduce_draws_plays_and_the_joint_motion_matches(taught):
    app = taught
    rig = load_rig("wam")
    lit: list[int | None] = []  # the active state at every highlight, while this test runs
    app.modeling.on_update(lambda what: what == "highlight" and lit.append(app.modeling.active_state))
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: START in c.nodes, 5.0)
        target = _starts(app).mean(0) + [0.0, -0.01, 0.01]
        i = _reproduce_from_gizmo(app, client, target)
        item = app.reproducing.items[i]
        assert np.allclose(item.positions[0], target) and item.controller == "extended"
        drawn = client.nodes[f"/reproductions/{i}"]["points"].reshape(-1, 2, 3)
        assert np.allclose(drawn[0, 0], target, atol=1e-6) and np.allclose(drawn[-1, 1], item.positions[-1], atol=1e-6)
        assert app.reproducing.wait_played(30.0)
        # Every step was shown on the robot; the robot's FK is the reproduction (where reachable).
        ks = np.array([k for k, _, _ in app.reproducing.played])
        assert np.array_equal(ks, np.arange(item.n))
        q = np.array([q for _, q, _ in app.reproducing.played])
        fk = np.array([rig.fk(dict(zip(item.joint_names, qk)))["racket"][:3, 3] for qk in q])
        reachable = item.ik_error < 1e-4
        assert reachable.mean() > 0.95
        assert np.max(np.linalg.norm(fk - item.positions, axis=1)[reachable]) < 1e-3
        # The robot ends where the reproduction ends; the drawn robot shows it.
        assert np.linalg.norm(app.reached["racket"][:3, 3] - item.positions[-1]) < 1e-3
        racket = [n for n in client.nodes if n.startswith("/robot/") and n.endswith("/racket")][0]
        client.wait_for(lambda c: np.linalg.norm(c.world_transform(racket)[:3, 3] - item.positions[-1]) < 1e-3, 5.0)
        # The active states lit up in turn (forward variable) and went back to plain at the end.
        shown = lit[:]
        assert len({s for s in shown if s is not None}) >= 2, shown
        assert shown[-1] is None and app.modeling.active_state is None
        # Kept in the session, with its joint trajectory.
        stored = app.session.reproductions[i]
        assert np.allclose(stored.x[:, :3], item.positions) and set(stored.joints) == set(rig.joint_names)


def _reached_end_error(app, i: int) -> float:
    return float(np.linalg.norm(app.reproducing.items[i].positions[-1] - _ends(app).mean(0)))


def test_the_reproduction_ends_where_the_demonstrations_end(taught):
    app = taught
    with HeadlessClient(app.url) as client:
        i = _reproduce_from_gizmo(app, client, _starts(app).mean(0))
        assert app.reproducing.wait_played(30.0)
        assert _reached_end_error(app, i) < 0.02


def test_a_push_during_playback_moves_the_robot_and_the_reproduction_still_ends(taught):
    app = taught
    rep = app.reproducing
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: START in c.nodes, 5.0)
        i = _reproduce_from_gizmo(app, client, _starts(app).mean(0) + [0.0, 0.01, 0.0])
        free = rep.items[i].positions.copy()  # the unpushed reproduction
        # Give it time to start, then push the hand 6 cm down within 0.3 s while it plays.
        client.wait_for(lambda c: rep.k > 20, 10.0)
        assert rep.playing
        here = app.reached["racket"][:3, 3]
        client.drag(GIZMO, here + np.linspace(0.0, 1.0, 7)[:, None] * [0.0, 0.0, -0.06])
        assert rep.wait_played(30.0)
        item = rep.items[i]
        assert item.perturb and len(app.session.demonstrations) == 4  # a push records no demonstration
        pushed = np.array([x for _, _, x in rep.played])
        steps = np.array([k for k, _, _ in rep.played])
        # While pushed, the robot was well away from where the free reproduction would have been
        # (which rests at its end once it has arrived); the pushed one came to rest too.
        assert item.settings["at_rest"]
        assert np.max(np.linalg.norm(pushed - free[np.minimum(steps, len(free) - 1)], axis=1)) > 0.03
        # The controller continued from the pushed state and came back to the same end.
        assert np.linalg.norm(item.positions[-1] - free[-1]) < 0.01
        assert np.linalg.norm(app.reached["racket"][:3, 3] - item.positions[-1]) < 2e-3
        # The played joint motion is what the session keeps for it.
        stored = app.session.reproductions[i]
        assert np.allclose(stored.x[:, :3], item.positions) and stored.settings.get("pushes") == len(item.perturb)
        # After playback the hand's gizmo belongs to the app again: a drag records.
        assert GIZMO not in app._extra_gizmos


def test_basic_controller_dmp_and_csv_export(taught):
    app = taught
    rep = app.reproducing
    with HeadlessClient(app.url) as client:
        client.set("Controller", "basic")
        client.set("Show DMP", True)
        client.wait_for(lambda c: rep.controller == "basic" and rep.show_dmp, 5.0)
        i = _reproduce_from_gizmo(app, client, _starts(app).mean(0))
        client.wait_for(lambda c: f"/dmp/{i}" in c.nodes, 5.0)
        item = rep.items[i]
        assert item.controller == "basic" and item.dmp_x.shape == item.positions.shape
        assert np.allclose(item.dmp_x[0], item.positions[0])
        assert not np.allclose(item.dmp_x, item.positions, atol=1e-3)  # a different model of the same motion
        assert rep.wait_played(30.0)
        client.click("Export joints CSV")
        name = item.name.replace(" ", "_").replace("(", "").replace(")", "") + ".csv"
        assert name == export_name(item.name)  # the file is named after the reproduction
        client.wait_for(lambda c: name in c.downloads, 10.0)
        data = client.downloads[name]
        rows = list(csv.reader(io.StringIO(data.decode())))
        assert rows[0] == ["time", *item.joint_names] and len(rows) == item.n + 1
        table = np.array(rows[1:], dtype=float)
        assert np.allclose(table[:, 0], item.t) and np.allclose(table[:, 1:], item.q, atol=1e-9)
        assert data == item.csv_bytes() and rep.error is None


def test_shift_click_picks_the_start_and_the_time_slider_scrubs(taught):
    app = taught
    rep = app.reproducing
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: START in c.nodes, 5.0)
        before = rep.start.copy()
        origin = before + np.array([1.0, -1.0, 0.5])
        aim = before + np.array([0.0, 0.03, 0.0])  # a click 3 cm beside the current start
        direction = (aim - origin) / np.linalg.norm(aim - origin)
        client.send({"type": "ScenePointerMessage", "event_type": "click", "ray_origin": tuple(map(float, origin)),
                     "ray_direction": tuple(map(float, direction)), "screen_pos": ((0.5, 0.5),), "modifier": "shift"})
        expected = origin + ((before - origin) @ direction) * direction  # the ray's point nearest the start
        client.wait_for(lambda c: np.allclose(rep.start, expected, atol=1e-9), 5.0)
        client.wait_for(lambda c: np.allclose(c.nodes[START]["position"], expected, atol=1e-6), 5.0)
        assert 0.01 < np.linalg.norm(expected - before) < 0.03
        client.set("Speed", 3.0)
        client.wait_for(lambda c: rep.speed == 3.0, 5.0)
        client.click("Reproduce")
        client.wait_for(lambda c: rep.playing, 10.0)
        assert rep.wait_played(30.0)
        item = rep.items[rep.current]
        assert np.allclose(item.positions[0], expected)
        # Scrub to 0.5 s: the robot shows that step.
        client.set("Time", 0.5)
        k = int(round(0.5 / (item.t[1] - item.t[0])))
        client.wait_for(lambda c: rep.played and rep.played[-1][0] == k, 5.0)
        assert np.linalg.norm(app.reached["racket"][:3, 3] - item.positions[k]) < 1e-3


def test_an_opened_session_lists_its_reproductions_and_plays_them(taught):
    app = taught
    rep = app.reproducing
    rep.set_start(_starts(app).mean(0))
    rep.reproduce(play=False)
    names = [item.name for item in rep.items]
    last = rep.items[-1].positions.copy()
    app.save_session("replay")
    assert app.open_session("replay")
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: len(rep.items) == len(names) and f"/reproductions/{len(names) - 1}" in c.nodes, 10.0)
        assert [item.name for item in rep.items] == names
        item = rep.items[-1]
        assert np.allclose(item.positions, last) and item.q_valid.all() and item.reproducer is None
        rep.play(len(names) - 1, from_start=True)
        assert rep.wait_played(30.0)
        assert [k for k, _, _ in rep.played] == list(range(item.n))
        # The robot plays the stored joint motion: it ends where the stored reproduction ends.
        assert np.linalg.norm(app.reached["racket"][:3, 3] - last[-1]) < 2e-3


# -- HOAP-3 feeding: two landmarks (plate, mouth) moved after teaching ---------------------------

PLATE_UP = np.array([0.0, 0.0, 0.06])    # the spoon starts above the plate
AT_MOUTH = np.array([-0.03, 0.0, 0.0])   # and ends in front of the mouth
MOVED = {"plate": [0.0, 0.04, 0.0], "mouth": [0.03, -0.03, 0.01]}


def _feed(app, d_plate, d_mouth) -> None:
    """One demonstration spoon -> mouth with the plate and the mouth moved by these offsets."""
    rig = app.rig
    plate = rig.landmarks["plate"].pose[:3, 3] + d_plate
    mouth = rig.landmarks["mouth"].pose[:3, 3] + d_mouth
    app.move_landmark("plate", plate)
    app.move_landmark("mouth", mouth)
    a, b = plate + PLATE_UP, mouth + AT_MOUTH
    u = np.linspace(0.0, 1.0, 21)[:, None]
    s = 3 * u**2 - 2 * u**3  # starts and ends at rest, as a hand does
    app.set_record_drags(False)
    app.drag_effector("spoon", np.linspace(app.reached["spoon"][:3, 3], a, 4), realtime=True)
    app.set_record_drags(True)
    app.drag_effector("spoon", a + (b - a) * s + np.sin(np.pi * s) * [0.0, 0.0, 0.04], realtime=True)


@pytest.fixture(scope="module")
def fed(tmp_path_factory):
    with running_app(robot="hoap3", new=True, sessions_dir=tmp_path_factory.mktemp("feeding")) as app:
        # The paper's 4 states (with 4 smooth demonstrations BIC keeps falling up to K = 12,
        # and one HMM per frame of 12 narrow states fused badly: the reproduction ended 16 cm
        # from the moved mouth with K = 12, 1.4 cm with K = 4); the default TP-HMM with them.
        app.modeling.set_k(by_bic=False, n_states=4)
        for d_plate, d_mouth in (([0.03, 0.02, 0], [0.0, -0.02, 0.02]), ([-0.03, 0.0, 0], [0.02, 0.03, 0.0]),
                                 ([0.0, -0.03, 0], [-0.02, 0.0, -0.02]), ([0.02, 0.03, 0], [0.0, 0.02, 0.03])):
            _feed(app, np.array(d_plate), np.array(d_mouth))
        assert len(app.session.demonstrations) == 4 and app.modeling.wait(30.0)
        rig = app.rig
        for name, offset in MOVED.items():
            app.move_landmark(name, rig.landmarks[name].pose[:3, 3] + offset)
        app.reproducing.set_start(app.landmark_poses()["plate"][:3] + PLATE_UP)
        i = app.reproducing.reproduce(play=False)
        yield app, app.reproducing.items[i]


def _moved_mouth_target(app) -> np.ndarray:
    return app.landmark_poses()["mouth"][:3] + AT_MOUTH


def test_two_moved_landmarks_are_used_where_they_are_now(fed):
    app, item = fed
    assert set(app.modeling.models()) == {"plate", "mouth"}
    # Two landmarks of one effector: one task-parameterized HMM (the default), fused once for
    # the landmarks where they are now.
    assert item.settings["fusion"] == "tp-hmm" and item.controller == "lqr"
    frames = {name: TaskFrame(pose_to_matrix(p)[:3, 3], pose_to_matrix(p)[:3, :3])
              for name, p in item.settings["landmarks"].items()}
    for name in ("plate", "mouth"):
        # Moved by position only (move_landmark without wxyz): the rig's orientation is kept.
        set_pose = app.rig.landmarks[name].pose
        assert np.allclose(frames[name].origin, set_pose[:3, 3] + MOVED[name])
        assert np.allclose(frames[name].rotation, set_pose[:3, :3])
    # Each frame's view, carried by its landmark's new pose, ends at that landmark: the mouth's
    # own goal is at the moved mouth, and so is the fused one the reproduction tracks.
    model = tp_model(app.modeling.models())
    fused, _, own, _ = model.fuse_goal(frames, [0, 1, 2], [3, 4, 5])
    assert np.linalg.norm(own[model.frame_names.index("mouth"), :3] - _moved_mouth_target(app)) < 0.02
    np.testing.assert_allclose(item.reproducer.fused.goal_position, fused[:3])
    assert np.linalg.norm(fused[:3] - _moved_mouth_target(app)) < 0.02


def test_the_reproduction_follows_the_moved_landmarks(fed):
    app, item = fed
    assert np.linalg.norm(item.positions[-1] - _moved_mouth_target(app)) < 0.02


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """rad between unit quaternions ``a`` and ``b``."""
    return float(2 * np.arccos(min(1.0, abs(float(a @ b)))))


def test_an_orientation_model_reproduces_poses(taught):
    """The WAM's rig learns the racket's orientation (P = 6): the reproduction is a pose
    trajectory with unit quaternions, it starts with the orientation the demonstrations had at
    the start (not the hand's as it stands: here the end of a turned stroke), arrives where the
    demonstration ended, and the IK follows position and face normal."""
    rig = load_rig("wam")
    app = taught
    result = app.modeling.results["ball"]
    assert len(result.settings["pos_dims"]) == 6 and result.settings["reference"] is not None
    # The hand stands where the first demonstration ended, turned by the stroke (recording off).
    first = app.session.demonstrations[0].poses["racket"]
    app.set_record_drags(False)
    app.drag_effector("racket", first[-1:, :3], first[-1, 3:], realtime=True)
    hand = matrix_to_pose(app.reached["racket"])[3:]
    assert _angle(hand, first[0, 3:]) > 0.3
    app.reproducing.set_start(first[0, :3])
    i = app.reproducing.reproduce(controller="extended", play=False)
    item = app.reproducing.items[i]
    assert item.x.shape[1] == 6 and item.base is not None
    # A step's IK target is the same whether computed alone (playback after a push) or with all.
    assert item.targets(3, 7).shape == (4, 4, 4) and np.allclose(item.targets(3, 7), item.targets()[3:7])
    stored = app.session.reproductions[i]
    assert stored.x.shape == (item.n, 7)
    assert np.allclose(np.linalg.norm(stored.x[:, 3:], axis=1), 1.0)
    # It starts at the start point with the demonstration's start orientation, turns as taught
    # and comes to rest where the demonstration ended.
    assert np.allclose(stored.x[0, :3], app.reproducing.start)
    assert _angle(stored.x[0, 3:], first[0, 3:]) < 0.1 < _angle(stored.x[0, 3:], hand)
    demonstrated = np.mean([_angle(d.poses["racket"][0, 3:], d.poses["racket"][-1, 3:])
                            for d in app.session.demonstrations])
    assert demonstrated > 0.1 and abs(_angle(stored.x[0, 3:], stored.x[-1, 3:]) - demonstrated) < 0.5 * demonstrated
    assert item.settings["at_rest"] and np.linalg.norm(item.positions[-1] - first[-1, :3]) < 0.02
    reachable = item.ik_error < 1e-4
    assert reachable.mean() > 0.9
    assert np.median(item.ik_angle_error[reachable]) < 0.02
    fk = np.array([rig.fk(dict(zip(item.joint_names, q)))["racket"][:3, 3] for q in item.q])
    assert np.max(np.linalg.norm(fk - item.positions, axis=1)[reachable]) < 1e-3


# -- failures behind the buttons are reported; the server keeps working ----------------------


def test_a_bad_speed_is_refused_and_an_error_in_a_step_stops_playback_with_a_message(taught):
    app = taught
    rep = app.reproducing
    assert rep.wait_played(30.0)
    for bad in (0.0, -1.0, float("nan"), SPEED_RANGE[1] + 1.0):
        with pytest.raises(ValueError, match="playback speed must be"):
            rep.speed = bad
    assert SPEED_RANGE[0] <= rep.speed <= SPEED_RANGE[1]
    rep.set_start(_starts(app).mean(0))
    i = rep.reproduce(play=False)
    item = rep.items[i]
    good_x = item.x
    item.x = item.x[:5]  # a broken rollout: step 5 has no target, its IK raises
    item.q_valid[:] = False
    rep.play(i, from_start=True)
    assert rep.wait_played(30.0)
    assert rep.error and rep.error.startswith("playback stopped") and not rep.playing
    assert rep._player.is_alive()  # the player thread survived
    item.x = good_x
    rep.speed = SPEED_RANGE[1]
    rep.play(i, from_start=True)
    assert rep.wait_played(30.0)
    assert [k for k, _, _ in rep.played] == list(range(item.n))
    assert rep.playing is False and rep._player.is_alive()


def test_a_failing_export_is_reported_and_the_server_keeps_working(taught):
    app = taught
    rep = app.reproducing
    rep.set_start(_starts(app).mean(0))
    i = rep.reproduce(play=False)

    def broken_send(name: str, data: bytes) -> None:
        raise OSError("the client went away")

    states = []
    rep.on_update(lambda what: what == "state" and states.append(rep.error))
    rep.export(i, broken_send).result(10.0)
    assert rep.error == "Export failed: the client went away" and rep.error in states
    with HeadlessClient(app.url) as client:  # the panel shows it
        client.wait_for(lambda c: any("Export failed" in str(e.get("_markdown", "")) for e in c.gui.values()), 5.0)
    # The same thread goes on working: a seek and a good export run.
    sent = {}
    rep.export(i, lambda name, data: sent.update({name: data})).result(10.0)
    assert rep.error is None and sent == {export_name(rep.items[i].name): rep.items[i].csv_bytes()}
    # A failing reproduce says what to do, and its future's result is None.
    start = rep.start
    rep.start = None
    assert rep.request().result(10.0) is None
    assert rep.error == "Reproduce failed: no start point: drag the start gizmo"
    rep.start = start


def test_reproduction_names_never_repeat(taught):
    app = taught
    rep = app.reproducing
    rep.set_start(_starts(app).mean(0))
    rep.reproduce(play=False)
    # A stored reproduction the list skips (not this robot's joints) still takes its number.
    stored = app.session.reproductions[-1]
    n = int(re.match(r"Reproduction (\d+)", rep.items[-1].name).group(1)) + 5
    app.session.reproductions.append(type(stored)(f"Reproduction {n} (elsewhere)", stored.t, stored.x, {},
                                                  stored.x[0].copy(), {}))
    i = rep.reproduce(controller="extended", play=False)
    names = [item.name for item in rep.items]
    assert len(set(names)) == len(names)
    assert rep.items[i].name == f"Reproduction {n + 1} (extended)"
    app.session.reproductions.pop(-2)  # leave the session as the other tests expect
