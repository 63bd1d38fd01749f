"""Reproductions: motion alternatives, landmarks, perturbations and far start points."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.bench._synthetic import DT, alternatives, reaching, two_landmarks
from teach_app.bench.fidelity import landmark_cases, landmark_errors
from teach_app.model import HMM, PAPER, Reproducer, TaskFrame, select_n_states
from teach_app.model.dmp import DMP


@pytest.fixture(scope="module")
def reach_model():
    demos = reaching(4, seed=11)
    return demos, HMM(6).fit(demos)


def test_reproduction_reaches_the_demonstrations_end(reach_model):
    demos, model = reach_model
    ro = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT).rollout(demos[0][0, :2], 300)
    assert ro.x.shape == (301, 2) and ro.dx.shape == (301, 2) and ro.h.shape == (301, 6)
    np.testing.assert_allclose(ro.h.sum(1), 1.0)
    assert np.linalg.norm(ro.x[-1] - np.mean([d[-1, :2] for d in demos], 0)) < 0.02


def test_basic_controller_equals_extended_with_zero_position_gain(reach_model):
    demos, model = reach_model
    x0 = demos[1][0, :2] + 0.01
    basic = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, controller="basic").rollout(x0, 150)
    ext = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, kp_max=0.0).rollout(x0, 150)
    # Semi-implicit Euler with kV = 1/dt, kP = 0 is the basic controller one step later in dx.
    np.testing.assert_allclose(ext.x[1:], basic.x[1:], atol=1e-12)


def test_far_start_gives_finite_weights_and_rollout(reach_model):
    demos, model = reach_model
    sd = np.sqrt(np.diagonal(model.covs, axis1=1, axis2=2))[:, :2].max(0)
    far = model.means[:, :2].max(0) + 100 * sd
    for controller in ("extended", "basic"):
        ro = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, controller=controller).rollout(far, 1000)
        assert np.all(np.isfinite(ro.x)) and np.all(np.isfinite(ro.h)), controller
        np.testing.assert_allclose(ro.h.sum(1), 1.0)


def test_batched_starts_equal_single_rollouts(reach_model):
    demos, model = reach_model
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    starts = np.stack([d[0, :2] for d in demos])
    batch = rep.rollout(starts, 100)
    assert batch.x.shape == (4, 101, 2)
    np.testing.assert_allclose(batch.x[2], rep.rollout(starts[2], 100).x, atol=1e-12)


@pytest.mark.parametrize("forward_pull", [True, False])
@pytest.mark.parametrize("scale", [1.0, 1000.0])  # in mm the log-densities need their shift
@pytest.mark.parametrize("start_offset, beta, tol", [(True, 0.1, 1.0), (False, 0.1, 1.0), (True, 1.0, 10.0),
                                                     (False, 1.0, 10.0)])
def test_the_one_start_loop_computes_what_the_batched_step_does(reach_model, forward_pull, scale, start_offset,
                                                                beta, tol):
    demos, _ = reach_model
    model = HMM(6).fit([d * scale for d in demos])
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, forward_pull=forward_pull,
                     start_offset=start_offset, emission_weight=beta)
    assert rep._lean is not None and (rep._to_goal is not None) == start_offset
    sd = np.sqrt(np.diagonal(model.covs, axis1=1, axis2=2))[:, :2].max(0)
    starts = [demos[0][0, :2] * scale, demos[2][0, :2] * scale + 2 * sd, model.means[:, :2].max(0) + 100 * sd]
    for i, x0 in enumerate(starts):
        push = {120: np.array([0.05, -0.05]) * scale}
        one = rep.rollout(x0, 300, dx0=np.array([0.1, 0.0]) * scale, perturb=push)
        ref = rep.rollout(x0[None], 300, dx0=np.array([0.1, 0.0]) * scale, perturb=push)
        # The far start's path amplifies rounding for a few dozen steps where the steep gain
        # ramp (control.GAIN_REACH) meets the forward variable switching states: how far the
        # two drift apart there depends on the BLAS kernels of the machine (up to 0.25 mm and
        # 1e-3 in h on one, 10x less on another). They agree to rounding before it (the first
        # 45 steps), stay close through it and agree again once the motion has settled.
        parts = [slice(None)] if i < 2 else [slice(0, 45), slice(-100, None)]
        for part in parts:
            # (beta = 1: the sharper forward variable amplifies rounding; tol 10 -> 1e-8.)
            np.testing.assert_allclose(one.x[part], ref.x[0][part], rtol=0, atol=tol * 1e-9 * scale)
            np.testing.assert_allclose(one.dx[part], ref.dx[0][part], rtol=tol * 1e-7, atol=tol * 1e-8 * scale)
            np.testing.assert_allclose(one.h[part], ref.h[0][part], rtol=0, atol=tol * 1e-9)
            np.testing.assert_allclose(one.kp[part], ref.kp[0][part], rtol=tol * 1e-9, atol=tol * 1e-6)
        np.testing.assert_allclose(one.x, ref.x[0], rtol=0, atol=1e-3 * scale)
        np.testing.assert_allclose(one.h, ref.h[0], rtol=0, atol=1e-2)
    assert Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, **PAPER)._lean is None


def test_bad_arguments_say_what_to_change(reach_model):
    _, model = reach_model
    with pytest.raises(ValueError, match="controller"):
        Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, controller="pid")
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    with pytest.raises(ValueError, match="coordinates"):
        rep.rollout(np.zeros(3), 10)
    with pytest.raises(ValueError, match="NaN"):
        rep.rollout(np.array([np.nan, 0.0]), 10)


def test_motion_alternatives_follow_the_start_region():
    alt = alternatives(4, seed=0)
    model, scores = select_n_states(alt.demos, range(2, 13))
    # Two separate chains: the priors split between two states, and no transition above 0.1
    # links a state that one variant's demonstrations use to one the other's use.
    assert np.sort(model.priors)[-2:].min() > 0.3
    used = np.zeros((2, model.n_states))
    for label, gamma in zip(alt.labels, model.posteriors(alt.demos)):
        used[label] += gamma.sum(0)
    owner = used.argmax(0)
    cross = model.trans[np.ix_(owner == 0, owner == 1)].max(initial=0), model.trans[np.ix_(owner == 1, owner == 0)].max(initial=0)
    assert max(cross) < 0.1 and set(owner) == {0, 1}, (owner, cross)
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    rng = np.random.default_rng(3)
    for variant in (0, 1):
        starts = alt.starts[variant] + rng.normal(0, 0.008, (5, 2))
        ro = rep.rollout(starts, 300)
        own = np.linalg.norm(ro.x - alt.vias[variant], axis=2).min(1)
        other = np.linalg.norm(ro.x - alt.vias[1 - variant], axis=2).min(1)
        # (the default choice of K is compact, 8 states here: a start off the demonstrations'
        # passes the via point within 2.9-3.1 cm; with the paper's BIC, 12 states, 1.4 cm)
        assert np.all(own < 0.035) and np.all(other > 0.3), (variant, own, other)


def test_two_landmarks_moved_the_reproduction_follows_them():
    # Layouts within the demonstrated range (the bench's), K = 12 per frame.
    models, inside, _ = landmark_cases()
    to_a, to_b = landmark_errors(models[12], inside[:5], {})
    assert np.all(to_a < 0.02) and np.all(to_b < 0.02), (to_a, to_b)


def test_frames_must_match_models():
    data = two_landmarks(3, seed=1)
    models = {name: HMM(4).fit(data.in_frame(name)) for name in "AB"}
    with pytest.raises(ValueError, match="frames"):
        Reproducer(models, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, frames={"A": TaskFrame.identity(2)})
    with pytest.raises(ValueError, match="rotation"):
        TaskFrame(np.zeros(2), np.array([[1.0, 0.0], [0.0, -1.0]]))


def test_the_papers_form_stays_available(reach_model):
    demos, model = reach_model
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, **PAPER)
    assert rep.position_target == "conditional" and rep.emission_weight == 1.0
    assert not rep.start_offset and rep.frame_gain == "min"
    assert 0 < rep.kp_max < 1.0 / DT**2
    assert np.all(np.isfinite(rep.rollout(demos[0][0, :2], 200).x))


def test_perturbation_is_recovered_by_the_hmm_but_not_by_the_dmp(reach_model):
    demos, model = reach_model
    x0 = demos[0][0, :2]
    goal = np.mean([d[-1, :2] for d in demos], 0)
    push = {100: np.array([0.06, -0.06])}
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    clean = np.linalg.norm(rep.rollout(x0, 300).x[-1] - goal)
    pushed = np.linalg.norm(rep.rollout(x0, 300, perturb=push).x[-1] - goal)
    assert pushed <= max(2 * clean, 0.01), (clean, pushed)
    # The DMP's phase keeps running through the push: the rest of its path is distorted.
    dmp = DMP(6).fit([d[:, :2] for d in demos], DT)
    free = dmp.rollout(x0, 300)
    hit = dmp.rollout(x0, 300, perturb=push)
    np.testing.assert_allclose(hit.s, free.s)
    assert np.abs(hit.x[100:200] - free.x[100:200]).max() > 0.03


def test_a_start_offset_is_carried_and_let_go_at_the_goal(reach_model):
    """A start moved 3 cm across the motion keeps its offset through the motion's first half
    (as the demonstrations do), lets it go on the way and ends on the goal. Measured along the
    path (the distance to the reproduction from the model's own start), not at equal times:
    a reproduction from elsewhere need not keep the same pace."""
    demos, model = reach_model
    goal = np.mean([d[-1, :2] for d in demos], 0)
    x0 = demos[0][0, :2]
    direction = demos[0][10, :2] - x0
    across = np.array([-direction[1], direction[0]]) / np.linalg.norm(direction)
    shifted = x0 + 0.03 * across
    ref = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT).rollout(x0, 300)
    for start_offset in (True, False):
        rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, start_offset=start_offset)
        ro = rep.rollout(shifted, 300)
        assert np.linalg.norm(ro.x[-1] - goal) < 0.02, start_offset
    ro = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT).rollout(shifted, 300)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ro.x, axis=0), axis=1))])
    along /= along[-1]
    apart = np.array([np.linalg.norm(ref.x - p, axis=1).min() for p in ro.x])
    assert np.median(apart[(along > 0.2) & (along < 0.4)]) > 0.015   # more than half of it still there
    assert np.median(apart[(along > 0.7) & (along < 0.9)]) < 0.01    # let go on the way to the goal


def test_each_state_heads_for_the_goal_of_its_own_chain():
    from teach_app.model._start_offset import chain_ends, goal_distances

    # Two left-to-right chains 0-1-2 and 3-4-5 (motion alternatives) ending in states 2 and 5.
    trans = np.zeros((6, 6))
    for a, b in ((0, 1), (1, 2), (3, 4), (4, 5)):
        trans[a, a], trans[a, b] = 0.9, 0.1
    trans[2, 2] = trans[5, 5] = 1.0
    finals = np.array([0, 0, 0.5, 0, 0, 0.5])
    np.testing.assert_array_equal(chain_ends(trans, finals), [2, 2, 2, 5, 5, 5])
    mu = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 5.0], [1.0, 5.0], [2.0, 5.0]])
    d = goal_distances(mu, trans, finals)
    assert d[2] == 0 and d[5] == 0 and d[0] > d[1] > 0 and np.isclose(d[0], d[3])
    # Unit-free: the same in millimetres.
    np.testing.assert_allclose(goal_distances(1000 * mu, trans, finals), d)


def test_one_paper_step_is_the_papers_equations(reach_model):
    """A step of ``**PAPER`` by hand (docs/method.md section 3), from the rollout's own state at step
    t: h_t ~ (h_{t-1} A) N(x_t)^1, dx_hat = sum h (M x + v), x_hat = E[x | dx] = sum h (M' dx + v'),
    kV = 1/dt, kP from the log-likelihood fraction, semi-implicit Euler."""
    from teach_app.model.analysis import max_stable_kp
    from teach_app.model.gaussian import log_density, regression

    demos, model = reach_model
    pos, vel = [0, 1], [2, 3]
    mu, cov = model.means[:, pos], model.covs[:, pos][:, :, pos]
    rep = Reproducer(model, pos_dims=pos, vel_dims=vel, dt=DT, **PAPER)
    ro = rep.rollout(demos[0][0, :2] + np.array([0.05, -0.05]), 200)
    a_v, b_v, _ = regression(model.means, model.covs, pos, vel)
    a_x, b_x, _ = regression(model.means, model.covs, vel, pos)
    bank = rep._banks[0]
    l_max = log_density(mu[:, None], mu, cov).diagonal().max()  # each state's density at its centre
    assert np.isclose(bank.l_max, l_max, rtol=1e-12)
    kp_max = 0.5 * max_stable_kp(model.means, model.covs, pos, vel, kv=1 / DT, dt=DT)
    assert np.isclose(rep.kp_max, kp_max, rtol=1e-12)
    # At the start, and where the forward variable passes from one state to the next.
    switch = int(np.argmax(np.sort(ro.h, 1)[:, -2]))
    assert np.sort(ro.h[switch])[-2] > 0.2
    for t in (0, switch):
        x, dx = ro.x[t], ro.dx[t]
        log_n = log_density(x[None], mu, cov)[0]
        h = (model.priors if t == 0 else ro.h[t - 1] @ model.trans) * np.exp(log_n - log_n.max())
        h /= h.sum()
        dx_hat = h @ (a_v @ x + b_v)
        x_hat = h @ (a_x @ dx + b_x)
        kp = kp_max * np.clip((l_max - log_n.max()) / (l_max - bank.l_min), 0, 1)
        dx1 = dx + DT * ((dx_hat - dx) / DT + (x_hat - x) * kp)
        np.testing.assert_allclose(ro.h[t], h, atol=1e-12)
        np.testing.assert_allclose(ro.kp[t], kp, rtol=1e-10)
        np.testing.assert_allclose(ro.dx[t + 1], dx1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ro.x[t + 1], x + DT * dx1, rtol=0, atol=1e-13)
        # Sensitive to the position target: the states' centres instead of E[x | dx] move dx1.
        centres = dx + DT * ((dx_hat - dx) / DT + (h @ mu - x) * kp)
        assert np.abs(centres - dx1).max() > 1e-6, t


def test_kv_one_over_dt_given_explicitly_is_the_default(reach_model):
    demos, model = reach_model
    x0 = demos[1][0, :2] + 0.01
    default = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    given = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, kv=1 / DT)
    assert given._lean is not None  # the one-start loop, not the 5x slower general step
    for start in (x0, np.stack([x0, x0 + 0.02])):
        a, b = default.rollout(start, 150), given.rollout(start, 150)
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.dx, b.dx)
    other = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, kv=0.5 / DT)
    assert other._lean is None and np.abs(other.rollout(x0, 150).x - default.rollout(x0, 150).x).max() > 1e-3


@pytest.mark.parametrize("batch", [False, True])
def test_bad_rollout_input_says_what_to_pass(reach_model, batch):
    demos, model = reach_model
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    x0 = np.stack([demos[0][0, :2]] * 3) if batch else demos[0][0, :2]
    for n in (-1, 2.5, "10", None):
        with pytest.raises(ValueError, match=r"n_steps must be an integer >= 0"):
            rep.rollout(x0, n)
    assert rep.rollout(x0, 0).x.shape[-2:] == (1, 2) and rep.rollout(x0, np.int64(3)).x.shape[-2:] == (4, 2)
    with pytest.raises(ValueError, match=r"dx0 contains NaN"):
        rep.rollout(x0, 10, dx0=np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"dx0 has shape \(3,\); pass the start point's shape"):
        rep.rollout(x0, 10, dx0=np.zeros(3))
    with pytest.raises(ValueError, match=r"perturb\[5\] has shape \(3,\); pass a displacement of shape \(2,\)"):
        rep.rollout(x0, 10, perturb={5: np.zeros(3)})
    with pytest.raises(ValueError, match=r"perturb\[5\] contains NaN"):
        rep.rollout(x0, 10, perturb={5: np.array([0.0, np.inf])})
    for key in (-1, 11, 2.0):
        with pytest.raises(ValueError, match=r"perturb key .* pass integers in 0\.\.10"):
            rep.rollout(x0, 10, perturb={key: np.zeros(2)})
    # Accepted: the last step, numpy integer keys, one displacement per start.
    per_start = np.zeros((3, 2)) if batch else np.zeros((1, 2))
    assert np.all(np.isfinite(rep.rollout(x0, 10, perturb={10: np.ones(2), np.int64(3): per_start}).x))


@pytest.fixture(scope="module")
def landmarks():
    return landmark_cases()


def test_the_forward_pull_keeps_fused_frames_from_stalling(landmarks):
    """K = 8 per frame on layouts drawn from the demonstrations' distribution: without the
    forward pull the position term and the desired velocity balance short of B on some
    layouts (docs/benchmarks.md, "The paper's form against the defaults"); with it every reproduction ends on B."""
    models, _, drawn = landmarks
    _, with_pull = landmark_errors(models[8], drawn, {})
    _, without = landmark_errors(models[8], drawn, {"forward_pull": False})
    assert with_pull.max() < 0.01 and without.max() > 0.03, (with_pull, without)


def test_the_gain_follows_the_frame_that_explains_the_position_worst(landmarks):
    models, inside, _ = landmarks
    layout, x0 = inside[0]
    frames = {n: TaskFrame(*layout[n]) for n in "AB"}
    reps = {g: Reproducer(models[12], pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, frames=frames, frame_gain=g)
            for g in ("max", "min")}
    assert Reproducer(models[12], pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, frames=frames).frame_gain == "max"
    # Per frame, the fraction (L_max - L(x)) / (L_max - L_min) at points along a reproduction.
    x = reps["max"].rollout(x0, 200).x[::20]
    per_frame = np.stack([np.clip((b.l_max - b.weights(x, None)[2]) * b.inv_range, 0, 1) for b in reps["max"]._banks])
    assert np.abs(per_frame[0] - per_frame[1]).max() > 0.01  # (the pick matters here)
    for gain, pick in (("max", np.max), ("min", np.min)):
        fraction = reps[gain]._fused_step(x, np.zeros_like(x), [None, None])[2]
        np.testing.assert_allclose(fraction, pick(per_frame, 0), rtol=1e-12)
    # The default ends nearer B on every layout than "min" does on any (docs/benchmarks.md).
    _, b_max = landmark_errors(models[12], inside[:5], {})
    _, b_min = landmark_errors(models[12], inside[:5], {"frame_gain": "min"})
    assert b_max.max() < b_min.min(), (b_max, b_min)


def test_the_default_ends_on_where_the_demonstrations_ended_even_after_a_push():
    """The goal attractor (docs/peers.md): pushed 5 cm across the path mid-motion, the default
    comes back within 1 cm of the demonstrations in under 0.3 s and ends on their end; without
    the attractor it settles beside it (HMM-GMR has no convergence guarantee)."""
    from scipy.spatial import cKDTree

    demos = reaching(4, seed=11)
    model = select_n_states(demos, range(2, 13))[0]
    goal = np.mean([d[-1, :2] for d in demos], 0)
    x0 = demos[0][0, :2]
    tangent = demos[0][90, :2] - demos[0][88, :2]
    push = {90: 0.05 * np.array([-tangent[1], tangent[0]]) / np.linalg.norm(tangent)}
    tree = cKDTree(np.concatenate([d[:, :2] for d in demos]))
    ends = {}
    for name, kwargs in (("default", {}), ("no attractor", {"goal_attractor": False})):
        ro = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, **kwargs).rollout(x0, 400, perturb=push)
        ends[name] = np.linalg.norm(ro.x[-1] - goal)
        if name == "default":
            back = np.flatnonzero(tree.query(ro.x[90:])[0] < 0.01)
            assert len(back) and back[0] * DT < 0.3, back[:3]
    assert ends["default"] < 1e-6 and ends["no attractor"] > 2e-3, ends


def test_without_learned_ends_the_goal_is_the_final_states_rest_point(reach_model):
    from teach_app.model._goal import state_goals
    from teach_app.model.gaussian import regression

    demos, model = reach_model
    bare = HMM.from_params(model.priors, model.trans, model.means, model.covs, finals=model.finals)
    rest = regression(model.means, model.covs, [2, 3], [0, 1])[1]   # E[x | dx = 0] per state
    np.testing.assert_allclose(state_goals(bare, [0, 1], [2, 3]), rest, atol=1e-15)
    np.testing.assert_allclose(state_goals(model, [0, 1], [2, 3]), model.ends[:, :2], atol=1e-15)
    final = int(np.argmax(model.finals))
    end = Reproducer(bare, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT).rollout(demos[0][0, :2], 400).x[-1]
    assert np.linalg.norm(end - rest[final]) < 1e-6


def test_the_default_gain_leaves_the_demonstrations_spread_alone(reach_model):
    """kP = kp_max clip((L_max - 2 - L(x)) / (0.25 (L_max - L_min)), 0, 1), L_min over the box of
    the states' centres: zero within two standard deviations of the best state, by hand."""
    from teach_app.model import control
    from teach_app.model.gaussian import log_density

    demos, model = reach_model
    pos = [0, 1]
    mu, cov = model.means[:, pos], model.covs[:, pos][:, :, pos]
    # (Without the start offset, which moves the point the densities see.)
    rep = Reproducer(model, pos_dims=pos, vel_dims=[2, 3], dt=DT, start_offset=False)
    bank = rep._banks[0]
    corners = np.array([[mu[:, 0].min(), mu[:, 1].min()], [mu[:, 0].max(), mu[:, 1].max()],
                        [mu[:, 0].min(), mu[:, 1].max()], [mu[:, 0].max(), mu[:, 1].min()]])
    l_max = log_density(mu[:, None], mu, cov).diagonal().max()
    assert np.isclose(bank.l_max, l_max, rtol=1e-12)
    assert bank.l_min <= log_density(corners, mu, cov).max(1).min() + 1e-9
    push = {60: np.array([0.04, -0.04])}
    for ro in (rep.rollout(demos[1][0, :2], 200, perturb=push),
               rep.rollout(demos[1][0, :2][None], 200, perturb=push)):   # the lean and the batched paths
        x, kp = np.atleast_3d(ro.x.reshape(-1, 201, 2))[0], ro.kp.reshape(-1, 201)[0]
        like = log_density(x, mu, cov).max(1)
        want = rep.kp_max * np.clip((l_max - control.GAIN_MARGIN - like) / (control.GAIN_REACH * (l_max - bank.l_min)), 0, 1)
        np.testing.assert_allclose(kp[:200], want[:200], rtol=1e-9, atol=1e-9 * rep.kp_max)
        assert np.any(kp == 0) and kp[61] > 0.01 * rep.kp_max   # off after the push, on the data before
    paper = Reproducer(model, pos_dims=pos, vel_dims=[2, 3], dt=DT, gain="paper")._banks[0]
    assert paper.l_top == paper.l_max and paper.l_min < bank.l_min
