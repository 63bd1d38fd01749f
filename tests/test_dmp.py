"""The DMP baseline: learning, reproduction, and the phase problem under perturbation."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.model.dmp import PHASE_END, DMP
from teach_app.model.metrics import rmse

DT = 0.02


def arc_demos(radii=(9.5, 10.0, 10.5, 10.2), n=100):
    """Half circles from (10 - 2r, 0) to (10, 0), minimum-jerk timing: at rest at both ends."""
    tau = np.linspace(0.0, 1.0, n)
    theta = np.pi * (1.0 - (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5))
    return [np.stack([r * np.cos(theta) - r + 10.0, r * np.sin(theta)], axis=1) for r in radii]


@pytest.fixture(scope="module")
def fitted():
    demos = arc_demos()
    return DMP(8).fit(demos, DT), demos


def test_reproduces_a_demonstration_and_ends_on_the_goal(fitted):
    dmp, demos = fitted
    np.testing.assert_allclose(dmp.goal_, [10.0, 0.0])
    assert dmp.kp == pytest.approx(dmp.kv ** 2 / 4)
    out = dmp.rollout(demos[1][0], 99)
    assert out.x.shape == out.dx.shape == (100, 2) and out.s.shape == (100,)
    assert rmse(out.x, demos[1]) < 0.1                      # radius 10: 1 % of the size
    assert np.linalg.norm(out.x[-1] - dmp.goal_) < 0.05
    # Long after the demonstrated duration the forcing has faded: at rest on the goal.
    late = dmp.rollout(demos[1][0], 400)
    np.testing.assert_allclose(late.x[-1], dmp.goal_, atol=1e-4)
    assert np.linalg.norm(late.dx[-1]) < 1e-3


def test_enough_kernels_replay_one_demonstration_almost_exactly():
    demo = arc_demos(radii=(10.0,))[0]
    few = DMP(4).fit([demo], DT).rollout(demo[0], 99)
    many = DMP(40).fit([demo], DT).rollout(demo[0], 99)
    assert rmse(many.x, demo) < 1e-3 < rmse(few.x, demo)


def test_phase_decays_to_one_percent_over_the_demonstration(fitted):
    dmp, demos = fitted
    duration = (len(demos[0]) - 1) * DT
    assert dmp.duration_ == pytest.approx(duration)
    assert dmp.alpha_ == pytest.approx(np.log(1 / PHASE_END) / duration)
    out = dmp.rollout(demos[0][0], 99)
    assert out.s[0] == 1.0 and out.s[-1] == pytest.approx(PHASE_END)
    np.testing.assert_allclose(out.s, np.exp(-dmp.alpha_ * DT * np.arange(100)))
    assert DMP(8, alpha=0.1).fit(demos, DT).alpha_ == 0.1
    h = dmp.activations(out.s)
    np.testing.assert_allclose(h.sum(1), 1.0)
    # Kernels follow the motion: the most active kernel index never goes back.
    assert np.all(np.diff(np.argmax(h, axis=1)) >= 0) and np.argmax(h[-1]) == 7


def test_lwr_solver_fits_less_closely_than_least_squares():
    demos = arc_demos()
    exact = DMP(8).fit(demos, DT).rollout(demos[1][0], 99)
    local = DMP(8, solver="lwr").fit(demos, DT).rollout(demos[1][0], 99)
    assert rmse(exact.x, demos[1]) < rmse(local.x, demos[1]) < 10.0


def test_perturbation_never_touches_the_phase_and_is_simply_damped_out(fitted):
    """After a push the remaining motion is time-driven: the difference from the unpushed
    rollout is the response of the bare spring-damper, whatever the state's place on the path."""
    dmp, demos = fitted
    t0, push = 40, np.array([2.0, -3.0])
    free = dmp.rollout(demos[1][0], 150)
    pushed = dmp.rollout(demos[1][0], 150, perturb={t0: push})
    np.testing.assert_array_equal(pushed.s, free.s)
    np.testing.assert_array_equal(pushed.x[:t0], free.x[:t0])
    np.testing.assert_allclose(pushed.x[t0], free.x[t0] + push)
    e, de = push.copy(), np.zeros(2)
    errors = [e.copy()]
    for _ in range(t0, 150):
        de = de + DT * (-dmp.kp * e - dmp.kv * de)
        e = e + DT * de
        errors.append(e.copy())
    np.testing.assert_allclose(pushed.x[t0:] - free.x[t0:], np.array(errors), atol=1e-9)


def test_pushed_ahead_along_the_path_the_dmp_goes_back(fitted):
    """The phase problem: pushed forwards along the demonstrated path, the DMP moves backwards
    (towards where the clock says it should be), and pushed backwards it cuts the corner
    instead of redoing the skipped part of the motion."""
    dmp, demos = fitted
    t0, lead = 40, 15
    free = dmp.rollout(demos[1][0], 150)
    tangent = free.dx[t0 + lead] / np.linalg.norm(free.dx[t0 + lead])
    ahead = dmp.rollout(demos[1][0], 150, perturb={t0: free.x[t0 + lead] - free.x[t0]})
    assert free.dx[t0 + lead] @ tangent > 20.0                 # the motion goes forwards there
    assert ahead.dx[t0 + 2] @ tangent < 0.0                    # ... the pushed DMP goes back
    back = dmp.rollout(demos[1][0], 150, perturb={t0: free.x[t0 - lead] - free.x[t0]})
    skipped_middle = free.x[t0 - lead // 2]
    closest = np.min(np.linalg.norm(back.x[t0:] - skipped_middle, axis=1))
    chord = np.linalg.norm(free.x[t0] - free.x[t0 - lead])
    assert closest > 0.1 * chord                               # never revisits the skipped part


def test_batched_rollout_equals_single_ones(fitted):
    dmp, demos = fitted
    starts = np.array([d[0] for d in demos])
    push = {30: np.array([[0.5, 0.0], [0.0, 0.5], [-1.0, 0.0], [0.0, 0.0]])}
    batch = dmp.rollout(starts, 80, perturb=push, dx0=np.array([1.0, 0.0]))
    assert batch.x.shape == batch.dx.shape == (4, 81, 2)
    for b in range(4):
        one = dmp.rollout(starts[b], 80, perturb={30: push[30][b]}, dx0=np.array([1.0, 0.0]))
        np.testing.assert_allclose(batch.x[b], one.x, atol=1e-12)
        np.testing.assert_allclose(batch.dx[b], one.dx, atol=1e-12)


def test_bad_input_says_what_to_change():
    with pytest.raises(ValueError, match="not fitted"):
        DMP(5).rollout(np.zeros(2), 10)
    with pytest.raises(ValueError, match="n_kernels"):
        DMP(0)
    with pytest.raises(ValueError, match="solver"):
        DMP(5, solver="svd")
    with pytest.raises(ValueError, match="T >= 3"):
        DMP(5).fit([np.zeros((2, 2))], DT)
    with pytest.raises(ValueError, match="NaN"):
        DMP(5).fit([np.full((10, 2), np.nan)], DT)
    with pytest.raises(ValueError, match="share P"):
        DMP(5).fit([np.zeros((10, 2)), np.zeros((10, 3))], DT)
    dmp = DMP(5).fit(arc_demos(), DT)
    with pytest.raises(ValueError, match="P = 2"):
        dmp.rollout(np.zeros(3), 10)


def test_same_push_hmm_reproducer_keeps_going_dmp_goes_back():
    """The paper's comparison (section V): the HMM forward variable follows the pushed state
    along the motion, the DMP's clock does not."""
    from teach_app.model import HMM, Reproducer

    demos = arc_demos()
    data = [np.hstack([x, np.vstack([np.zeros((1, 2)), np.diff(x, axis=0) / DT])]) for x in demos]
    reproducer = Reproducer(HMM(8).fit(data), pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    dmp = DMP(8).fit(demos, DT)
    t0, lead = 40, 15
    for name, rollout in (("hmm", reproducer.rollout), ("dmp", dmp.rollout)):
        free = rollout(demos[1][0], 150)
        shift = free.x[t0 + lead] - free.x[t0]
        pushed = rollout(demos[1][0], 150, perturb={t0: shift})
        tangent = free.dx[t0 + lead] / np.linalg.norm(free.dx[t0 + lead])
        going = pushed.dx[t0 + 2] @ tangent
        if name == "hmm":
            assert going > 0.5 * (free.dx[t0 + lead] @ tangent)
            assert np.linalg.norm(pushed.x[-1] - free.x[-1]) < 0.5
        else:
            assert going < 0.0
