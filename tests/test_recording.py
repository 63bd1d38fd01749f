"""teach_app.recording: drag samples -> uniform-rate demonstrations."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.recording import (DemonstrationRecorder, RecordingError, estimate_velocity, resample,
                                 trimmed_times)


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
    v = estimate_velocity(x, dt)
    finite_diff = np.gradient(x, dt, axis=0)
    assert np.std(v - 0.3) < 0.25 * np.std(finite_diff - 0.3)
    assert abs(np.median(v) - 0.3) < 0.01


def test_trimmed_times_cuts_idle_ends_and_gaps_between_drags():
    t = np.array([0.0, 1.0, 1.05, 1.10, 5.0, 5.05, 5.10, 9.0])
    moving = np.array([False, True, True, False, True, True, False])
    segment = np.array([1, 1, 1, 1, 2, 2, 2, 2])
    new_t, keep = trimmed_times(t, moving, segment, gap=0.05)
    assert keep.tolist() == [False, True, True, True, True, True, True, False]
    assert np.allclose(new_t, [0.0, 0.05, 0.10, 0.15, 0.20, 0.25])


def test_recorder_makes_a_uniform_demonstration_of_a_one_second_drag():
    rec = DemonstrationRecorder(dt=0.01)
    times = _jittered_times(22)
    rec.begin_segment()
    for i, t in enumerate(times):
        s = min(max(i - 1, 0), 20) / 20  # first sample = drag start, then 20 moves
        rec.add(t, {"hand": _still_pose(0.2 * s)}, {"j1": s, "j2": -s})
    r = rec.finish()
    assert 90 <= len(r.t) <= 110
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


def test_two_drags_make_one_demonstration_without_the_pause():
    rec = DemonstrationRecorder(dt=0.01)
    x = 0.0
    for seg_start in (0.0, 10.0):  # a 9 s pause between two 0.5 s drags
        rec.begin_segment()
        rec.add(seg_start, {"hand": _still_pose(x)}, {"j1": x})
        for k in range(1, 11):
            x += 0.01
            rec.add(seg_start + 0.05 * k, {"hand": _still_pose(x)}, {"j1": x})
    r = rec.finish()
    assert r.duration == pytest.approx(1.05, abs=0.011)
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
