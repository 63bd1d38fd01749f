"""Background learning: task-space training data, per-frame fits, the spawn-process Learner.

Real worker processes throughout (one Learner shared by the module, so spawn's start-up is
paid once, plus one that gets killed).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from teach_app.kinematics import load_rig
from teach_app.learning.fitting import store_results
from teach_app.learning import FitCancelled, FitResult, Learner, fit_frames
from teach_app.model.selection import DEFAULT_CRITERION, PASS, REG, SETTLED, STALL_REG
from teach_app.poses import quat_to_matrix
from teach_app.recording import estimate_velocity
from teach_app.session import Session
from teach_app.learning.training_data import (FrameData, frame_data, mean_start, orientations, rotation_vectors,
                                     session_frames, training_data)

BALL = np.array([0.6, -0.3, 1.0, 1.0, 0.0, 0.0, 0.0])


def _smooth(n: int) -> np.ndarray:
    u = np.linspace(0.0, 1.0, n)
    return u * u * (3.0 - 2.0 * u)


def wam_session(n_demos: int = 4, n_samples: int = 150, dt: float = 0.01, seed: int = 0,
                ball: np.ndarray = BALL) -> Session:
    """Racket swings from beside the robot to the ball, each a little different."""
    rng = np.random.default_rng(seed)
    joints = load_rig("wam").joint_names
    session = Session.new("wam")
    for _ in range(n_demos):
        s = _smooth(n_samples)
        start = np.array([0.35, 0.10, 0.90]) + 0.03 * rng.normal(size=3)
        end = ball[:3] + 0.01 * rng.normal(size=3)
        x = start + (end - start) * s[:, None] + np.outer(np.sin(np.pi * s), [0.0, 0.0, 0.12 + 0.02 * rng.normal()])
        angles = np.stack([-0.5 + 0.8 * s, 0.2 * np.sin(np.pi * s)], axis=1)
        q = Rotation.from_euler("zy", angles).as_quat(scalar_first=True)
        session.add_demonstration(np.arange(n_samples) * dt, {"racket": np.hstack([x, q])},
                                  {j: np.zeros(n_samples) for j in joints}, {"ball": ball})
    return session


def _pose(xyz, yaw: float) -> np.ndarray:
    return np.concatenate([xyz, Rotation.from_euler("z", yaw).as_quat(scalar_first=True)])


def hoap3_session(n_demos: int = 4, n_samples: int = 120, seed: int = 1) -> Session:
    """Spoon from the plate to the mouth; both landmarks move (and turn) between demos."""
    rng = np.random.default_rng(seed)
    session = Session.new("hoap3")
    for m in range(n_demos):
        plate = _pose(np.array([0.22, -0.16, 0.22]) + [0.04 * m - 0.06, 0.03 * rng.normal(), 0.0], 0.3 * m - 0.4)
        mouth = _pose(np.array([0.23, 0.05, 0.28]) + [0.0, 0.04 * m - 0.06, 0.02 * rng.normal()], 0.5 - 0.25 * m)
        s = _smooth(n_samples)
        x = plate[:3] + (mouth[:3] - plate[:3]) * s[:, None] + np.outer(np.sin(np.pi * s), [0.0, 0.0, 0.05])
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n_samples, 1))
        session.add_demonstration(np.arange(n_samples) * 0.01, {"spoon": np.hstack([x, q])}, {},
                                  {"plate": plate, "mouth": mouth})
    return session


class Collector:
    """Everything a Learner delivers, with a condition to wait on."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.progress: list[tuple[int, dict, float]] = []
        self.results: dict[int, dict[str, FitResult]] = {}
        self.previews: dict[int, dict[str, FitResult]] = {}

    def on_progress(self, job: int, info: dict) -> None:
        with self.cond:
            self.progress.append((job, info, time.monotonic()))
            self.cond.notify_all()

    def on_result(self, job: int, results: dict[str, FitResult]) -> None:
        with self.cond:
            assert job not in self.results, "a job's result was delivered twice"
            provisional = {r.provisional for r in results.values()}
            assert len(provisional) == 1, "a delivery mixes provisional and final results"
            if provisional.pop():
                assert job not in self.previews, "a job's preview was delivered twice"
                self.previews[job] = results
            else:
                self.results[job] = results
            self.cond.notify_all()

    def wait(self, predicate, timeout: float = 30.0) -> None:
        with self.cond:
            assert self.cond.wait_for(predicate, timeout), "timed out waiting for the learner"

    def result(self, job: int, timeout: float = 30.0) -> dict[str, FitResult]:
        self.wait(lambda: job in self.results, timeout)
        return self.results[job]


@pytest.fixture(scope="module")
def learner_and_events():
    events = Collector()
    with Learner(on_progress=events.on_progress, on_result=events.on_result) as learner:
        yield learner, events


def _check_model(result: FitResult, k: int, d: int) -> None:
    assert result.ok, result.error
    assert result.n_states == k
    assert result.priors.shape == (k,) and result.trans.shape == (k, k)
    assert result.means.shape == (k, d) and result.covs.shape == (k, d, d) and result.finals.shape == (k,)
    for name in ("priors", "trans", "means", "covs", "finals"):
        assert np.all(np.isfinite(getattr(result, name))), name
    assert np.isclose(result.priors.sum(), 1.0) and np.allclose(result.trans.sum(1), 1.0)
    np.linalg.cholesky(result.covs)
    assert len(result.log_likelihoods) >= 1 and np.all(np.isfinite(result.log_likelihoods))
    assert result.model().n_states == k


# -- training data (no process) ----------------------------------------------------------------

def test_training_data_in_the_ball_frame():
    ball = _pose([0.6, -0.3, 1.0], 0.7)
    session = wam_session(3, ball=ball)
    assert session_frames(session) == ["ball"]
    data = frame_data(session, "ball")
    assert (data.frame, data.effector, data.pos_dims, data.vel_dims) == ("ball", "racket", [0, 1, 2], [3, 4, 5])
    assert data.dt == pytest.approx(0.01) and len(data.demos) == 3 and not data.orientation
    rot = quat_to_matrix(ball[3:])
    for demo, arr in zip(session.demonstrations, data.demos):
        world = demo.poses["racket"][:, :3]
        assert arr.shape == (150, 6)
        np.testing.assert_allclose(arr[:, :3], (world - ball[:3]) @ rot, atol=1e-12)
        np.testing.assert_allclose(arr[:, 3:], estimate_velocity(world, 0.01) @ rot, atol=1e-9)
    world = frame_data(session, "world")
    np.testing.assert_allclose(world.demos[0][:, :3], session.demonstrations[0].poses["racket"][:, :3])


def test_orientation_as_rotation_vectors_round_trips():
    session = wam_session(3, ball=_pose([0.6, -0.3, 1.0], -0.4))
    data = frame_data(session, "ball", orientation=True)
    assert data.orientation and data.pos_dims == list(range(6)) and data.vel_dims == list(range(6, 12))
    assert data.demos[0].shape == (150, 12) and np.isclose(np.linalg.norm(data.reference), 1.0)
    local = Rotation.from_euler("z", -0.4).inv()
    for demo, arr in zip(session.demonstrations, data.demos):
        expected = local * Rotation.from_quat(demo.poses["racket"][:, 3:], scalar_first=True)
        back = orientations(arr[:, 3:6], data.reference)
        np.testing.assert_allclose(np.abs(np.sum(back * expected.as_quat(scalar_first=True), 1)), 1.0, atol=1e-12)
        np.testing.assert_allclose(arr[:, 9:], estimate_velocity(arr[:, 3:6], 0.01), atol=1e-12)
    # Relative to the mean orientation, the rotation vectors stay small (no wrap-around).
    assert max(np.abs(d[:, 3:6]).max() for d in data.demos) < 0.6
    q = Rotation.from_euler("x", [[0.1], [-0.2]]).as_quat(scalar_first=True)
    np.testing.assert_allclose(rotation_vectors(q, np.array([1.0, 0, 0, 0])), [[0.1, 0, 0], [-0.2, 0, 0]], atol=1e-12)


def test_landmark_frames_are_r_transpose_x_minus_o():
    session = hoap3_session()
    assert session_frames(session) == ["plate", "mouth"]
    frames = training_data(session)
    assert [f.frame for f in frames] == ["plate", "mouth"]
    for data in frames:
        assert data.effector == "spoon"
        for demo, arr in zip(session.demonstrations, data.demos):
            o, rot = demo.landmarks[data.frame][:3], quat_to_matrix(demo.landmarks[data.frame][3:])
            x = demo.poses["spoon"][:, :3]
            np.testing.assert_allclose(arr[:, :3], (rot.T @ (x - o).T).T, atol=1e-12)
            np.testing.assert_allclose(arr[:, 3:], (rot.T @ estimate_velocity(x, 0.01).T).T, atol=1e-9)
    # Each demonstration ends at the mouth: in the mouth frame the ends coincide, in the plate
    # frame (which moved differently) they do not.
    ends = {f.frame: np.array([d[-1, :3] for d in f.demos]) for f in frames}
    assert np.ptp(ends["mouth"], axis=0).max() < 1e-9 < np.ptp(ends["plate"], axis=0).max()


def test_session_without_landmarks_learns_in_the_world_frame():
    session = Session.new("wam")
    for demo in wam_session(2).demonstrations:
        session.add_demonstration(demo.t, demo.poses, demo.joints)
    assert session_frames(session) == ["world"]
    assert frame_data(session).effector == "racket"
    hoap3 = Session.new("hoap3")
    for demo in hoap3_session(2).demonstrations:
        still_hand = np.tile([0.2, 0.1, 0.3, 1.0, 0.0, 0.0, 0.0], (demo.n_samples, 1))
        hoap3.add_demonstration(demo.t, {"l_hand": still_hand, "spoon": demo.poses["spoon"]}, {})
    data = frame_data(hoap3)
    assert data.frame == "world" and data.effector == "spoon"  # the task's effector, not the first
    np.testing.assert_array_equal(data.demos[1][:, :3], hoap3.demonstrations[1].poses["spoon"][:, :3])
    with pytest.raises(ValueError, match="no pose of effector"):
        frame_data(hoap3, effector="racket")


def test_short_and_degenerate_data_become_messages():
    session = Session.new("wam")
    session.add_demonstration(np.arange(3) * 0.01, {"racket": np.tile(BALL, (3, 1))}, {}, {"ball": BALL})
    [result] = fit_frames(session).values()
    assert not result.ok and "3 samples" in result.error and result.priors is None
    with pytest.raises(ValueError, match="has no model"):
        result.model()
    still = Session.new("wam")
    still.add_demonstration(np.arange(50) * 0.01, {"racket": np.tile(BALL, (50, 1))}, {}, {"ball": BALL})
    [result] = fit_frames(still).values()
    assert not result.ok and "constant" in result.error
    empty = fit_frames(Session.new("hoap3"))
    assert list(empty) == ["world"] and "no enabled demonstrations" in empty["world"].error


def test_store_results_replaces_and_drops_stale_models():
    session = wam_session(2)
    [(frame, fitted)] = fit_frames(session, n_states=2).items()
    old = fitted.record()
    for name in ("ball", "world", "plate"):  # "world", "plate": frames no longer learned
        session.set_model(name, old)
    results = fit_frames(session, n_states=3)
    store_results(session, results)
    assert list(session.models) == ["ball"] and session.models["ball"].priors.shape == (3,)
    np.testing.assert_array_equal(session.models["ball"].means, results["ball"].means)
    # A frame whose fit failed keeps no old model either (it would be reproduced as if new).
    store_results(session, {"ball": FitResult("ball", error="too little data")})
    assert session.models == {}


def test_mean_start_is_the_mean_first_position_of_enabled_demonstrations():
    session = wam_session(3)
    firsts = [d.poses["racket"][0, :3] for d in session.demonstrations]
    np.testing.assert_allclose(mean_start(session, "racket"), np.mean(firsts, axis=0), rtol=0, atol=1e-15)
    session.demonstrations[0].enabled = False
    np.testing.assert_allclose(mean_start(session, "racket"), np.mean(firsts[1:], axis=0), rtol=0, atol=1e-15)
    assert mean_start(session, "spoon") is None and mean_start(session, None) is None
    assert mean_start(Session.new("wam"), "racket") is None


def test_fit_frames_cancels_at_the_next_iteration():
    data = frame_data(wam_session(2), "ball")
    seen = []
    with pytest.raises(FitCancelled):
        fit_frames(data, n_states=4, tol=-np.inf, progress=seen.append, cancel=lambda: len(seen) >= 3)
    assert len(seen) == 3 and [i["iteration"] for i in seen] == [1, 2, 3]


# -- the Learner (real worker processes) -------------------------------------------------------

def test_learner_fits_with_the_papers_bic_by_name(learner_and_events):
    learner, events = learner_and_events
    session = wam_session(4)
    job = learner.submit(session, {"criterion": "bic"})
    [(frame, result)] = events.result(job).items()
    assert frame == "ball"
    assert set(result.bic) == set(range(1, 13)) and all(np.isfinite(list(result.bic.values())))
    assert result.n_states == min(result.bic, key=result.bic.get)
    _check_model(result, result.n_states, 6)
    assert result.settings["chosen_by"] == "bic" and result.settings["effector"] == "racket"
    ll = np.array(result.log_likelihoods)
    # EM climbs (the covariance regularisation may cost a hair at the end, where it stops).
    assert ll[-1] > ll[0] and np.all(np.diff(ll) > -1e-4 * np.abs(ll[1:]))
    mine = [info for j, info, _ in events.progress if j == job]
    assert {i["phase"] for i in mine} == {"bic"} and {i["K"] for i in mine} == set(range(1, 13))
    fractions = [i["fraction"] for i in mine]
    assert all(0.0 <= f <= 1.0 for f in fractions) and fractions == sorted(fractions)
    assert {i["K"]: i["bic"] for i in mine if "bic" in i} == pytest.approx(result.bic)
    stored = session.set_model(frame, result.record())
    np.testing.assert_array_equal(stored.means, result.means)
    assert stored.settings["n_states"] == result.n_states and len(stored.settings["bic"]) == 12
    back = FitResult.from_record(frame, stored)
    assert back.bic == result.bic and back.log_likelihoods == result.log_likelihoods
    np.testing.assert_array_equal(back.finals, result.finals)
    np.testing.assert_array_equal(back.ends, result.ends)  # the reproduction's goal (HMM.ends)
    np.testing.assert_array_equal(back.model().ends, result.ends)
    np.testing.assert_array_equal(back.covs, result.covs)


def test_the_default_criterion_chooses_the_smallest_k_that_reproduces_the_demonstrations(learner_and_events):
    learner, events = learner_and_events
    session = wam_session(4)
    job = learner.submit(session)
    result = events.result(job)["ball"]
    assert result.settings["chosen_by"] == result.settings["criterion"] == DEFAULT_CRITERION == "reproduction"
    # The search goes up from K = 1 and stops at the first K that reproduces every demonstration
    # (else it scores them all and takes the smallest near the best).
    k = result.n_states
    assert all(np.isfinite(list(result.bic.values()))) and k < 12
    if max(result.bic) == k:
        assert sorted(result.bic) == list(range(1, k + 1)) and result.bic[k] <= PASS
    else:  # or once SETTLED more states did not change its choice (else it scores them all)
        assert sorted(result.bic) in (list(range(1, min(k + SETTLED, 12) + 1)), list(range(1, 13)))
        assert result.bic[k] <= 1.1 * min(result.bic.values()) + 0.005
    assert result.settings["reg"] in (REG, STALL_REG)  # the selection's, or its refit of a stalling K
    _check_model(result, k, 6)


def test_a_preview_comes_first_then_the_bic_choice(learner_and_events):
    learner, events = learner_and_events
    job = learner.submit(wam_session(4, seed=7), {"preview_states": 4, "candidates": range(2, 9), "criterion": "bic"})
    final = events.result(job)["ball"]
    preview = events.previews[job]["ball"]
    assert preview.provisional and not final.provisional
    _check_model(preview, 4, 6)
    assert list(preview.bic) == [4] and preview.settings["chosen_by"] == "fixed"
    assert set(final.bic) == set(range(2, 9)) and final.settings["chosen_by"] == "bic"
    assert final.bic[4] == preview.bic[4]  # the preview's fit is reused, not redone
    ks = [info["K"] for j, info, _ in events.progress if j == job]
    n_first = next(i for i, k in enumerate(ks) if k != 4)
    assert n_first > 0 and 4 not in ks[n_first:]  # K=4 ran first, and only once
    # No preview when K is fixed.
    fixed = learner.submit(wam_session(4, seed=7), {"preview_states": 4, "n_states": 3})
    assert events.result(fixed)["ball"].n_states == 3 and fixed not in events.previews


def test_learner_honours_a_fixed_number_of_states(learner_and_events):
    learner, events = learner_and_events
    job = learner.submit(wam_session(4, seed=3), {"n_states": 5, "orientation": True})
    result = events.result(job)["ball"]
    _check_model(result, 5, 12)
    assert list(result.bic) == [5] and result.settings["chosen_by"] == "fixed"
    assert result.settings["orientation"] and len(result.settings["reference"]) == 4
    assert {info["phase"] for j, info, _ in events.progress if j == job} == {"em"}


def test_newer_submission_supersedes_a_running_fit(learner_and_events):
    learner, events = learner_and_events
    # Without a stopping tolerance this fit would run 12 x 3000 EM iterations (over a minute).
    slow = learner.submit(wam_session(8, n_samples=200), {"tol": -np.inf, "max_iter": 3000})
    events.wait(lambda: any(j == slow for j, _, _ in events.progress))
    fast = learner.submit(wam_session(4, seed=5), {"n_states": 3})
    submitted = time.monotonic()
    result = events.result(fast, timeout=20)["ball"]
    _check_model(result, 3, 6)
    time.sleep(0.3)  # anything of the slow job still in flight would arrive now
    assert slow not in events.results
    assert not [t for j, _, t in events.progress if j == slow and t >= submitted]
    assert any(j == fast for j, _, _ in events.progress)
    assert not learner.busy


def test_cancel_stops_the_running_fit(learner_and_events):
    learner, events = learner_and_events
    job = learner.submit(wam_session(8, n_samples=200), {"tol": -np.inf, "max_iter": 3000})
    events.wait(lambda: any(j == job for j, _, _ in events.progress))
    assert learner.busy
    learner.cancel()
    assert not learner.busy
    learner.ping(timeout=15)  # the worker is free again long before the fit would have ended
    time.sleep(0.2)
    assert job not in events.results


def test_a_failing_callback_does_not_stop_the_learner(learner_and_events):
    learner, events = learner_and_events
    calls = []

    def explode(job, results):
        with events.cond:
            calls.append(job)
            events.cond.notify_all()
        raise RuntimeError("callback bug")

    learner.on_result = explode
    try:
        first = learner.submit(wam_session(3), {"n_states": 2})
        events.wait(lambda: first in calls)
    finally:
        learner.on_result = events.on_result
    _check_model(events.result(learner.submit(wam_session(3), {"n_states": 2}))["ball"], 2, 6)


def test_learner_survives_bad_data_and_bad_settings(learner_and_events):
    learner, events = learner_and_events
    short = Session.new("wam")
    short.add_demonstration(np.arange(3) * 0.01, {"racket": np.tile(BALL, (3, 1))}, {}, {"ball": BALL})
    bad = events.result(learner.submit(short))
    assert list(bad) == ["ball"] and not bad["ball"].ok and "at least" in bad["ball"].error
    with pytest.raises(ValueError, match="unknown learning settings"):
        learner.submit(short, {"n_sates": 3})
    with pytest.raises(ValueError, match="positive integer"):
        learner.submit(short, {"n_states": 0})
    good = events.result(learner.submit(wam_session(4), {"n_states": 4}))
    _check_model(good["ball"], 4, 6)


def test_two_landmark_frames_give_two_models(learner_and_events):
    learner, events = learner_and_events
    session = hoap3_session()
    results = events.result(learner.submit(session, {"n_states": 4}))
    assert list(results) == ["plate", "mouth"]
    for frame, result in results.items():
        _check_model(result, 4, 6)
        data = np.concatenate(frame_data(session, frame).demos)
        # The states cover the frame's data: every mean lies inside its bounding box.
        assert np.all(result.means >= data.min(0) - 1e-9) and np.all(result.means <= data.max(0) + 1e-9)
    # The demonstrations all end at the mouth: the mouth frame's last state sits near its
    # origin and is much tighter than the plate frame's (the paper's "which frame matters").
    spread = {}
    for frame, result in results.items():
        last = np.argmax(result.finals)
        spread[frame] = np.trace(result.covs[last, :3, :3])
    last = np.argmax(results["mouth"].finals)
    assert np.linalg.norm(results["mouth"].means[last, :3]) < 0.02
    assert spread["mouth"] < 0.5 * spread["plate"]


def test_frame_data_can_be_submitted_directly(learner_and_events):
    learner, events = learner_and_events
    data = FrameData.from_dict(frame_data(hoap3_session(), "plate").to_dict())
    results = events.result(learner.submit([data], {"candidates": [2, 3]}))
    assert list(results) == ["plate"] and set(results["plate"].bic) == {2, 3}


def test_a_killed_worker_gives_an_error_and_a_fresh_worker():
    events = Collector()
    with Learner(on_progress=events.on_progress, on_result=events.on_result) as learner:
        pid = learner.ping()
        job = learner.submit(wam_session(4), {"tol": -np.inf, "max_iter": 3000})
        events.wait(lambda: any(j == job for j, _, _ in events.progress))
        os.kill(pid, signal.SIGKILL)
        failed = events.result(job)["ball"]
        assert not failed.ok and "stopped" in failed.error
        result = events.result(learner.submit(wam_session(4), {"n_states": 3}))["ball"]
        _check_model(result, 3, 6)
        assert learner.ping() != pid
    learner.shutdown()  # idempotent
    with pytest.raises(RuntimeError, match="shut down"):
        learner.submit(wam_session(2))


def test_shutdown_ends_a_worker_that_does_not_answer():
    events = Collector()
    learner = Learner(on_progress=events.on_progress, on_result=events.on_result)
    assert events.result(learner.submit(wam_session(3), {"candidates": [1, 2, 3]}))["ball"].ok
    pid = learner.ping()
    deadline = time.monotonic() + 30.0  # (a helper still starting would fail noisily once orphaned)
    while not _helper_started(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(pid, signal.SIGSTOP)  # stuck (or still importing on a busy machine)
    # (A shutdown that waits for it fails here rather than hangs: it goes on after 8 s.)
    threading.Timer(8.0, lambda: pid in _children() and os.kill(pid, signal.SIGCONT)).start()
    started = time.monotonic()
    learner.shutdown()
    assert time.monotonic() - started < 4.0  # (SHUTDOWN_GRACE, then a kill)
    with pytest.raises(ProcessLookupError):  # ended and reaped (the pool's own thread may reap it)
        os.kill(pid, 0)


def _children() -> set[int]:
    return {p.pid for p in multiprocessing.active_children()}


def _helper_started(worker: int) -> bool:
    """The worker's helper has run its initializer: its parent watch is a second thread (Linux)."""
    try:
        with open(f"/proc/{worker}/task/{worker}/children") as f:
            helpers = f.read().split()
        return bool(helpers) and all(_threads(int(h)) > 1 for h in helpers)
    except (OSError, ValueError):
        return True  # cannot tell here: go on


def _threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(next(line for line in f if line.startswith("Threads:")).split()[1])


def test_a_sweep_split_between_the_worker_and_its_helper_gives_the_in_process_fit(learner_and_events):
    # The learner's worker fits every other candidate in its helper process: the same curve and
    # the same model as fit_frames in this process, one candidate after another.
    learner, events = learner_and_events
    assert learner.sweep_processes == 2
    session = wam_session(4, seed=2)
    for settings in ({}, {"criterion": "bic", "candidates": range(1, 7)}):
        result = events.result(learner.submit(session, settings))["ball"]
        here = fit_frames(session, **settings)["ball"]
        assert result.n_states == here.n_states and result.bic == pytest.approx(here.bic, rel=1e-12)
        np.testing.assert_allclose(result.means, here.means, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="sweep_processes"):
        Learner(sweep_processes=0)
