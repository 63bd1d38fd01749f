"""LQR tracking of a state sequence against the direct batch solution, and the runaway guard."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.bench._synthetic import DT, reaching
from teach_app.model import HMM, Reproducer
from teach_app.model.guard import Region, guard
from teach_app.model._tracking import StateTracker


def three_states() -> HMM:
    means = np.array([[0.0, 0.0, 0.2, 0.1], [0.1, 0.05, 0.2, 0.0], [0.2, 0.05, 0.0, 0.0]])
    rng = np.random.default_rng(0)
    covs = []
    for sd in (0.05, 0.005, 0.002):
        a = rng.normal(size=(4, 4)) * 0.3 + np.eye(4)
        covs.append(sd**2 * a @ a.T)
    trans = np.array([[0.8, 0.2, 0.0], [0.0, 0.8, 0.2], [0.0, 0.0, 1.0]])
    return HMM.from_params(np.array([1.0, 0.0, 0.0]), trans, means, np.array(covs), finals=np.array([0, 0, 1.0]))


def test_feedback_equals_the_batch_least_squares_solution():
    # Over the plan the optimal controls minimise a quadratic in all of them at once; beyond
    # it the resting solution's value z'Pz - 2 z'p stands for the infinite tail. Solve that
    # quadratic directly (z = S z0 + U u stacked) and compare every control and state.
    model = three_states()
    tracker = StateTracker(model, [0, 1], [2, 3], DT, durations=np.array([4, 5, 6]))
    plan = tracker.plan(0)
    n, p = len(plan.states), 2
    a, b, r = tracker.a, tracker.b, tracker.r
    big_p, small_p, _, _ = tracker._rest
    z0 = np.array([0.03, -0.02, 0.0, 0.0])
    # z_t = A^t z0 + sum_{s<t} A^(t-1-s) B u_s for t = 0..n
    s = np.stack([np.linalg.matrix_power(a, t) for t in range(n + 1)])
    u_map = np.zeros((n + 1, 4, n, p))
    for t in range(1, n + 1):
        for j in range(t):
            u_map[t, :, j] = np.linalg.matrix_power(a, t - 1 - j) @ b
    h = np.kron(np.eye(n), r)
    g = np.zeros(n * p)
    for t in range(n + 1):
        q, target = ((big_p, np.linalg.solve(big_p, small_p)) if t == n else
                     (tracker.precision[plan.states[t]], tracker.mu[plan.states[t]]))
        m = u_map[t].reshape(4, n * p)
        h += m.T @ q @ m
        g += m.T @ q @ (s[t] @ z0 - target)
    u = np.linalg.solve(h, -g).reshape(n, p)
    z = z0.copy()
    for t in range(n):
        feedback = plan.feedforward[t] - plan.gains[t] @ z
        np.testing.assert_allclose(feedback, u[t], rtol=1e-7, atol=1e-9)
        z = a @ z + b @ u[t]


def test_tracking_rests_on_the_goal_and_recovers_from_a_push():
    model = three_states()
    goal = (np.array([0.21, 0.06, 0.0, 0.0]), np.diag([1e-6, 1e-6, 1e-4, 1e-4]))
    tracker = StateTracker(model, [0, 1], [2, 3], DT, goal=goal)
    start, still = np.array([[0.01, 0.0]]), np.zeros((1, 2))
    x, dx, h, kp = tracker.rollout(start, still, 600, {})
    np.testing.assert_allclose(x[-1, 0], goal[0][:2], atol=1e-3)
    assert np.linalg.norm(dx[-1, 0]) < 1e-3 and np.all(kp > 0)
    pushed, _, _, _ = tracker.rollout(start, still, 600, {40: np.array([0.05, -0.05])})
    np.testing.assert_allclose(pushed[-1, 0], goal[0][:2], atol=1e-3)
    # A batch of starts is the same as one at a time; h is the planned state.
    two = np.array([[0.01, 0.0], [-0.02, 0.03]])
    xb, _, hb, _ = tracker.rollout(two, np.zeros((2, 2)), 200, {})
    np.testing.assert_allclose(xb[:, 0], tracker.rollout(start, still, 200, {})[0][:, 0], atol=1e-12)
    assert hb.shape == (201, 2, 3) and np.allclose(hb.sum(-1), 1.0) and hb[0, 0, 0] == 1.0


def test_lqr_on_a_learned_reaching_model_ends_near_the_demonstrations_end():
    demos = reaching(4, seed=2)
    model = HMM(6).fit(demos)
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, controller="lqr")
    out = rep.rollout(demos[0][0, :2], 400)
    goal = np.mean([d[-1, :2] for d in demos], 0)
    assert np.linalg.norm(out.x[-1] - goal) < 0.03
    with pytest.raises(ValueError, match="tracks one model"):
        Reproducer({"a": model, "b": model}, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, controller="lqr",
                   frames={"a": None, "b": None})


def test_guard_stops_at_the_bound_and_says_why():
    t = np.linspace(0.0, 1.0, 101)[:, None]
    x = np.hstack([t, 0.0 * t])  # along x from 0 to 1 m
    dx = np.ones_like(x) * [1.0, 0.0]
    region = Region.around([x[:40]], margin=0.1)  # the box reaches to x = 0.49
    held, vel, verdict = guard(x, dx, region)
    assert verdict.stop_step == 49 and "leave the region" in verdict.message and "10.0 cm" in verdict.message
    np.testing.assert_array_equal(held[49:], np.repeat(x[49:50], 52, 0))
    assert np.all(vel[49:] == 0) and np.all(region.contains(held))
    # Inside the region and on the goal: nothing to say.
    _, _, ok = guard(x[:40] * 0 + x[39], dx[:40] * 0, region, goal=x[39])
    assert ok.stop_step is None and ok.message is None
    # A goal outside the region: the hand does not move.
    still, _, outside = guard(x, dx, region, goal=np.array([2.0, 0.0]))
    assert outside.stop_step == 0 and "outside the region" in outside.message
    assert np.all(still == x[0])
    # Ending away from the goal, or still moving, is reported without a stop.
    _, _, miss = guard(x[:40], dx[:40] * 0, region, goal=x[20])
    assert miss.stop_step is None and "from the goal" in miss.message
    _, _, moving = guard(x[:40], dx[:40], region)
    assert "still moving" in moving.message
    with pytest.raises(ValueError, match="margin"):
        Region.around([x], margin=-1.0)


def test_reproducer_with_a_region_stops_every_start_that_leaves_it():
    demos = reaching(4, seed=3)
    model = HMM(6).fit(demos)
    region = Region.around([d[:, :2] for d in demos], margin=0.02)
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, region=region)
    inside = rep.rollout(demos[0][0, :2], 300)
    assert inside.stop_step is None and np.all(region.contains(inside.x))
    # A push outside that comes back is let be (the push is no step of the motion's own) ...
    start = demos[0][0, :2]
    batch = rep.rollout(np.array([start, start]), 300, perturb={50: np.array([[0.0, 0.0], [0.5, 0.0]])})
    assert batch.stop_step == [None, None] and not region.contains(batch.x[1, 50])
    assert region.contains(batch.x[1, -1]) and np.all(np.diff(region.outside_by(batch.x[1, 50:])) <= 1e-12)
    # ... a motion that moves out of the region stops before it leaves, and says so.
    half = Region.around([d[: len(d) // 2, :2] for d in demos], margin=0.0, points=[start])
    cut = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, region=half).rollout(start, 300)
    assert cut.stop_step is not None and "leave the region" in cut.message
    assert np.all(half.contains(cut.x)) and np.all(cut.x[cut.stop_step:] == cut.x[cut.stop_step])
