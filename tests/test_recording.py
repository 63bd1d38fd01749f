"""teach_app.recording: drag samples -> uniform-rate demonstrations."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.recording import (DemonstrationRecorder, RecordingError, estimate_velocity, kept_samples, resample,
                                 still_runs)


def _still_pose(x: float) -> np.ndarray:
    return np.array([x, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


def _jittered_times(n: int, seed: int = 0, start: float = 50.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return start + np.concatenate([[0.0], np.cumsum(rng.uniform(0.035, 0.065, n - 1))])


def test_resample_is_uniform_and_passes_through_samples():
    t = np.array([10.0, 10.04, 10.11, 10.15, 10.2])
    x = np.stack([t ** 2, np.sin(t)], axis=1)
    tu, xu = resample(t, x, 0.01)
    assert np.allclose(np.diff(tu), 0.01) and tu[0] == 0.0 and len(tu) == 21
    for ti, xi in zip(t - t[0], x):  # PCHIP interpolates: every sample is on the curve.
        k = int(round(ti / 0.01))
        if abs(tu[k] - ti) < 1e-9:
            assert np.allclose(xu[k], xi)


def test_resample_of_pchip_has_no_overshoot_on_a_step():
    t = np.arange(6) * 0.05
    x = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])[:, None]
    _, xu = resample(t, x, 0.01)
    assert xu.min() >= -1e-12 and xu.max() <= 1.0 + 1e-12


def test_velocity_estimate_does_not_amplify_noise():
    dt = 0.01
    t = np.arange(200) * dt
    rng = np.random.default_rng(1)
    x = (0.3 * t)[:, None] + rng.normal(0.0, 2e-4, (200, 1))  # 0.2 mm noise on a 0.3 m/s line
    v = estimate_velocity(x, dt, at_rest=False)  # a motion under way at both ends
    finite_diff = np.gradient(x, dt, axis=0)
    assert np.std(v - 0.3) < 0.25 * np.std(finite_diff - 0.3)
    assert abs(np.median(v) - 0.3) < 0.01


def test_kept_samples_cut_the_lead_compress_pauses_and_end_on_a_rest():
    moving = np.array([0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 1, 1, 0], dtype=bool)
    assert still_runs(moving) == [(0, 3), (5, 11), (13, 14)]
    keep = kept_samples(moving, lead=1, pause=2, rest=3)
    # one sample of lead, the motion, the 6-sample pause as its 2 ends, the motion, the one
    # still sample at the end padded to 3
    assert keep.tolist() == [2, 3, 4, 5, 10, 11, 12, 13, 13, 13]
    long_tail = np.array([1, 1, 1] + [0] * 10, dtype=bool)
    assert kept_samples(long_tail, lead=0, pause=2, rest=3).tolist() == [0, 1, 2, 3, 8, 12]


def _drag(rec: DemonstrationRecorder, times: np.ndarray, x: np.ndarray, release: float | None = None):
    rec.begin_segment()
    for t, xi in zip(times, x):
        rec.add(float(t), {"hand": _still_pose(xi)}, {"j1": xi})
    if release is not None:
        rec.release(release)
    return rec.finish()


def _min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u ** 2)


def test_a_drag_released_while_moving_comes_to_rest_at_the_released_pose():
    times = np.arange(0.0, 0.81, 0.03)
    x = 0.3 * _min_jerk(times / 1.0)  # cut at 80 % of a 1 s motion: still fast
    rec = DemonstrationRecorder(rest=0.3)
    r = _drag(rec, times, x, release=times[-1] + 0.01)
    v = r.velocities["hand"][:, 0]
    assert r.poses["hand"][-1, 0] == pytest.approx(x[-1], abs=1e-9)
    assert np.allclose(r.poses["hand"][-30:, 0], x[-1], atol=1e-9)  # 0.3 s at the released pose
    assert abs(v[-1]) < 1e-6 and v.max() > 0.3  # at rest at the end, fast before
    assert v.min() > -1e-6  # slowing down never overshoots into going back


def test_a_hold_before_the_release_is_shortened_and_ends_on_the_released_pose():
    times = np.concatenate([np.arange(0.0, 1.01, 0.04), [3.0]])  # 2 s of hold (no updates), then release
    x = 0.2 * _min_jerk(times / 1.0)
    x[-1] += 0.001  # the hand crept a millimetre while holding
    r = _drag(DemonstrationRecorder(rest=0.3), times, x)
    assert r.duration < 1.4  # the 2 s hold is 0.3 s now
    assert r.poses["hand"][-1, 0] == pytest.approx(x[-1])
    assert abs(r.velocities["hand"][-1, 0]) < 0.01


def test_a_pause_halfway_is_shortened_and_keeps_its_slowing_down_and_speeding_up():
    rng = np.random.default_rng(3)
    t1 = np.arange(0.0, 0.61, 0.03)
    t2 = np.arange(2.0, 2.61, 0.03)  # a 1.4 s pause with updates from a trembling hand
    hold = np.arange(0.63, 2.0, 0.03)
    times = np.concatenate([t1, hold, t2])
    x = np.concatenate([0.1 * _min_jerk(t1 / 0.6), 0.1 + 0.0005 * rng.standard_normal(len(hold)),
                        0.1 + 0.1 * _min_jerk((t2 - 2.0) / 0.6)])
    r = _drag(DemonstrationRecorder(pause=0.2, rest=0.3), times, x)
    assert 1.2 + 0.15 < r.duration < 1.2 + 0.2 + 0.3 + 0.25  # the two moves, a 0.2 s pause, the rest
    speed = np.abs(r.velocities["hand"][:, 0])
    slow = int(np.argmin(speed[20:100])) + 20  # the pause
    assert speed[slow] < 0.02 and speed[:slow].max() > 0.2 and speed[slow:].max() > 0.2
    # it slows down into the pause gradually (min-jerk), not in one step
    slowing = speed[:slow][np.argmax(speed[:slow]):]
    assert np.count_nonzero((slowing > 0.02) & (slowing < 0.2)) >= 10
    assert abs(r.poses["hand"][-1, 0] - 0.2) < 1e-3


def test_millimetre_noise_and_jitter_neither_fake_motion_nor_spoil_the_velocity():
    rng = np.random.default_rng(5)
    times = np.cumsum(rng.uniform(0.6, 1.4, 80) / 30.0)  # 30 Hz, +-40 % jitter
    u = np.clip((times - 0.3) / 1.2, 0.0, 1.0)
    truth = 0.3 * _min_jerk(u)
    x = truth + rng.normal(0.0, 1e-3, len(times))  # 1 mm noise, also while still
    r = _drag(DemonstrationRecorder(), times, x, release=times[-1] + 0.5)
    t = r.t
    v = r.velocities["hand"][:, 0]
    peak = 0.3 * 1.875 / 1.2
    assert abs(v.max() - peak) < 0.15 * peak
    assert r.duration < 1.2 + 0.6  # the still start and end did not count as motion
    rec = DemonstrationRecorder()
    with pytest.raises(RecordingError, match="moved only"):  # noise alone is no drag
        _drag(rec, times, 1e-3 * rng.standard_normal(len(times)))
    assert len(t) == len(v)


def test_recorder_makes_a_uniform_demonstration_of_a_one_second_drag():
    rec = DemonstrationRecorder(dt=0.01)
    times = _jittered_times(22)
    rec.begin_segment()
    for i, t in enumerate(times):
        s = min(max(i - 1, 0), 20) / 20  # first sample = drag start, then 20 moves
        rec.add(t, {"hand": _still_pose(0.2 * s)}, {"j1": s, "j2": -s})
    r = rec.finish()
    assert 90 + 30 <= len(r.t) <= 110 + 30  # the drag, then 0.3 s at rest
    assert np.allclose(np.diff(r.t), 0.01)
    assert r.poses["hand"].shape == (len(r.t), 7) and r.velocities["hand"].shape == (len(r.t), 3)
    assert np.allclose(np.linalg.norm(r.poses["hand"][:, 3:], axis=1), 1.0)
    assert np.all(np.diff(r.poses["hand"][:, 0]) >= -1e-12)  # monotone path stays monotone
    assert np.allclose(r.joints["j2"], -r.joints["j1"])
    assert 0.1 < np.median(r.velocities["hand"][:, 0]) < 0.3


def test_recorder_rejects_short_and_motionless_drags():
    rec = DemonstrationRecorder()
    for i, t in enumerate(_jittered_times(20)):
        rec.add(t, {"hand": _still_pose(1e-4 * i)}, {"j1": 0.0})
    with pytest.raises(RecordingError, match="moved only"):
        rec.finish()
    rec = DemonstrationRecorder()
    for i, t in enumerate(_jittered_times(3)):
        rec.add(t, {"hand": _still_pose(0.05 * i)}, {"j1": 0.0})
    with pytest.raises(RecordingError, match="lasted"):
        rec.finish()
    with pytest.raises(RecordingError):
        DemonstrationRecorder().finish()


def test_two_drags_make_one_demonstration_with_the_pause_between_them_shortened():
    rec = DemonstrationRecorder(dt=0.01, pause=0.2, rest=0.3)
    x = 0.0
    for seg_start in (0.0, 10.0):  # a 9 s pause between two 0.5 s drags
        rec.begin_segment()
        rec.add(seg_start, {"hand": _still_pose(x)}, {"j1": x})
        for k in range(1, 11):
            x += 0.01
            rec.add(seg_start + 0.05 * k, {"hand": _still_pose(x)}, {"j1": x})
        rec.release(seg_start + 0.55)
    r = rec.finish()
    assert 1.0 + 0.2 + 0.3 - 0.2 < r.duration < 1.0 + 0.2 + 0.3 + 0.2
    assert r.poses["hand"][-1, 0] == pytest.approx(0.2)
    assert np.all(np.diff(r.poses["hand"][:, 0]) > -1e-12)


def test_quaternion_signs_are_made_continuous_before_resampling():
    rec = DemonstrationRecorder(dt=0.01)
    angles = np.linspace(0.0, 0.6, 12)
    for i, (t, a) in enumerate(zip(np.arange(12) * 0.05, angles)):
        q = np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)]) * (-1 if i % 2 else 1)
        rec.add(t, {"hand": np.concatenate([[0.0, 0.0, 0.0], q])}, {"j1": a})
    r = rec.finish()
    q = r.poses["hand"][:, 3:]
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0.99)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
