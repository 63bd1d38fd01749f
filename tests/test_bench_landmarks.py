"""The landmark scenes of ``teach-app bench landmarks``: what they generate, and one measured row."""

from __future__ import annotations

import numpy as np

from teach_app.bench._landmark_scenes import FEEDING_3D, VIA_END, demonstrate, layout_offsets
from teach_app.bench.landmarks import OPTIONS, Case, reproduce, summarise
from teach_app.model import TPHMM, demos_in_frames


def test_demonstrations_pass_their_waypoints_in_the_landmarks_frames():
    demos = demonstrate(VIA_END, 4, seed=3)
    for world, frames in zip(demos.world, demos.poses):
        assert world.shape[1] == 4 and abs(len(world) - 300) < 60
        assert np.abs(world[[0, -1], 2:]).max() < 0.01  # at rest at both ends (m/s, one-sided differences)
        assert np.linalg.norm(world[:, :2] - frames["V"].origin, axis=1).min() < 0.01
        # V is approached along its own x axis: 7 cm before it on that axis.
        assert np.linalg.norm(world[:, :2] - frames["V"].to_world(np.array([-0.07, 0.0])), axis=1).min() < 0.01
        assert np.linalg.norm(world[-1, :2] - frames["E"].origin) < 0.01
    lo, hi = demos.range()
    assert np.all(hi[:, :2] <= VIA_END.offset) and np.all(hi[:, 2] <= VIA_END.yaw)
    rng = np.random.default_rng(0)
    for _ in range(20):
        inside = layout_offsets(demos, 1.0, rng)
        assert np.all((inside >= lo - 1e-12) & (inside <= hi + 1e-12))
        beyond = layout_offsets(demos, 2.0, rng)
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        assert np.isclose(np.abs((beyond - centre) / half).max(), 2.0)


def test_one_reproduction_is_measured_with_the_guard():
    demos = demonstrate(FEEDING_3D, 5, seed=1)
    pos, vel = [0, 1, 2], [3, 4, 5]
    case = Case("feeding", 5, demos_in_frames(demos.world, demos.poses, pos, vel), [w[:, :3] for w in demos.world],
                pos, vel, 0.01, FEEDING_3D.vias, FEEDING_3D.end)
    model = TPHMM(8).fit(case.framed)
    frames = FEEDING_3D.layout(layout_offsets(demos, 1.0, np.random.default_rng(2)))
    row = reproduce(OPTIONS["TP-HMM K=10, LQR (proposed default)"], model, case, frames,
                    FEEDING_3D.path(frames, np.random.default_rng(3), 2)[0])
    assert row["via"] < 0.02 and row["end"] < 0.02 and not row["left"] and not row["runaway"]
    summary = summarise([row, dict(row, end=0.08, runaway=True)])
    assert summary["end > 5 cm"] == 1 and summary["runaways"] == 1 and summary["via & end < 2 cm %"] == 50.0
