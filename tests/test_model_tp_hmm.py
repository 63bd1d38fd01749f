"""The task-parameterized HMM against a direct (slow, obvious) implementation, its fusion of
frames against the direct product formula, and its reproduction of moved landmarks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from teach_app.bench._synthetic import DT, landmark_layout, two_landmarks
from teach_app.model import HMM, Reproducer, TaskFrame
from teach_app.model.tp_hmm import TPHMM, demos_in_frames


def framed_data(n_demos: int = 5, seed: int = 0, n: int = 120) -> tuple[dict[str, list[np.ndarray]], list]:
    data = two_landmarks(n_demos, seed=seed, n=n)
    poses = [{n: TaskFrame(*p[n]) for n in "AB"} for p in data.poses]
    return demos_in_frames(data.world, poses, [0, 1], [2, 3]), poses


def direct_log_b(model: TPHMM, framed: dict[str, list[np.ndarray]]) -> np.ndarray:
    """``(N, K)``: sum over frames of scipy's log-densities, state by state."""
    xs = [np.concatenate(framed[n]) for n in model.frame_names]
    return np.stack([sum(multivariate_normal(model.means[k, j], model.covs[k, j]).logpdf(xs[j])
                         for j in range(model.n_frames)) for k in range(model.n_states)], axis=1)


def direct_forward_backward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, lengths: list[int]):
    """Log-space forward-backward, one sequence and one step at a time."""
    with np.errstate(divide="ignore"):  # (a hard zero is a log of -inf, as it should be)
        log_a, log_priors = np.log(trans), np.log(priors)
    gammas, xi_sum, firsts, lls = [], np.zeros_like(trans), [], []
    start = 0
    for n in lengths:
        lb = log_b[start:start + n]
        alpha, beta = np.empty_like(lb), np.zeros_like(lb)
        alpha[0] = log_priors + lb[0]
        for t in range(1, n):
            alpha[t] = logsumexp(alpha[t - 1][:, None] + log_a, axis=0) + lb[t]
        for t in range(n - 2, -1, -1):
            beta[t] = logsumexp(log_a + (lb[t + 1] + beta[t + 1])[None], axis=1)
        ll = logsumexp(alpha[-1])
        gamma = np.exp(alpha + beta - ll)
        for t in range(n - 1):
            xi_sum += np.exp(alpha[t][:, None] + log_a + (lb[t + 1] + beta[t + 1])[None] - ll)
        gammas.append(gamma)
        firsts.append(gamma[0])
        lls.append(ll)
        start += n
    return np.concatenate(gammas), xi_sum, np.array(firsts), float(np.sum(lls))


def test_score_posteriors_and_em_step_equal_the_direct_implementation():
    framed, _ = framed_data()
    model = TPHMM(4, max_iter=5).fit(framed)
    lengths = [len(d) for d in framed["A"]]
    gamma, xi_sum, firsts, ll = direct_forward_backward(direct_log_b(model, framed), model.priors, model.trans,
                                                        lengths)
    assert model.score(framed) == pytest.approx(ll, rel=1e-10)
    np.testing.assert_allclose(np.concatenate(model.posteriors(framed)), gamma, atol=1e-9)
    # One EM step: the same responsibilities give every frame its own weighted moments.
    xs = {n: np.concatenate(framed[n]) for n in model.frame_names}
    weight = gamma.sum(0)
    expected_means = np.stack([[gamma[:, k] @ xs[n] / weight[k] for n in model.frame_names] for k in range(4)])
    expected_covs = np.empty_like(model.covs)
    for k in range(4):
        for j, n in enumerate(model.frame_names):
            centred = xs[n] - expected_means[k, j]
            expected_covs[k, j] = (gamma[:, k, None] * centred).T @ centred / weight[k]
            expected_covs[k, j] += np.diag(model.reg * xs[n].var(0))
    before = model.em_step(framed)
    assert before == pytest.approx(ll, rel=1e-10)
    np.testing.assert_allclose(model.priors, firsts.mean(0), atol=1e-10)
    np.testing.assert_allclose(model.trans, xi_sum / xi_sum.sum(1, keepdims=True), atol=1e-9)
    np.testing.assert_allclose(model.means, expected_means, atol=1e-10)
    np.testing.assert_allclose(model.covs, expected_covs, rtol=1e-8, atol=1e-12)


def test_one_frame_is_the_plain_hmm():
    framed, _ = framed_data(seed=1)
    tp = TPHMM(5, reg=1e-3).fit({"A": framed["A"]})
    plain = HMM(5, reg=1e-3).fit(framed["A"])
    assert tp.n_iter_ == plain.n_iter_
    np.testing.assert_allclose(tp.means[:, 0], plain.means, atol=1e-10)
    np.testing.assert_allclose(tp.covs[:, 0], plain.covs, atol=1e-12)
    np.testing.assert_allclose(tp.trans, plain.trans, atol=1e-10)
    assert tp.score({"A": framed["A"]}) == pytest.approx(plain.score(framed["A"]), rel=1e-12)
    assert tp.n_parameters == plain.n_parameters


def test_fit_improves_likelihood_and_learns_the_frame_that_matters():
    framed, _ = framed_data(6, seed=2)
    model = TPHMM(6, reg=0.0, max_iter=40).fit(framed)
    ll = np.array(model.log_likelihoods_)
    assert np.all(np.diff(ll) > -1e-9 * np.abs(ll[1:]))
    model = TPHMM(6).fit(framed)
    assert model.means.shape == (6, 2, 4) and model.covs.shape == (6, 2, 4, 4) and model.frame_names == ("A", "B")
    # The motion ends on B: the last state is narrow in B's frame and wide in A's.
    last = int(np.argmax(model.finals))
    spread = np.sqrt(np.linalg.eigvalsh(model.covs[last, :, :2, :2]).max(-1))
    assert spread[1] < 0.3 * spread[0]
    # The goal (last samples) seen from B is B's origin, at rest.
    np.testing.assert_allclose(model.goal_means[1], 0.0, atol=0.01)


def direct_product(model: TPHMM, frames: dict[str, TaskFrame]) -> tuple[np.ndarray, np.ndarray]:
    means, covs = [], []
    for k in range(model.n_states):
        info, shift = np.zeros((4, 4)), np.zeros(4)
        for j, name in enumerate(model.frame_names):
            r = np.kron(np.eye(2), frames[name].rotation)  # [x, dx] both rotated
            mu = r @ model.means[k, j] + np.r_[frames[name].origin, 0.0, 0.0]
            lam = np.linalg.inv(r @ model.covs[k, j] @ r.T)
            info += lam
            shift += lam @ mu
        covs.append(np.linalg.inv(info))
        means.append(covs[-1] @ shift)
    return np.array(means), np.array(covs)


def test_fuse_equals_the_product_of_the_frames_gaussians_in_the_world():
    framed, _ = framed_data(seed=3)
    model = TPHMM(5).fit(framed)
    layout = landmark_layout(np.random.default_rng(4))
    frames = {n: TaskFrame(*layout[n]) for n in "AB"}
    world = model.fuse(frames, [0, 1], [2, 3])
    means, covs = direct_product(model, frames)
    np.testing.assert_allclose(world.means, means, atol=1e-10)
    np.testing.assert_allclose(world.covs, covs, rtol=1e-8, atol=1e-14)
    np.testing.assert_array_equal(world.trans, model.trans)
    # Moving every landmark by one rigid motion moves the fused states by it.
    g = TaskFrame(np.array([0.3, -0.2]), TaskFrame.identity(2).rotation @ np.array([[0.6, -0.8], [0.8, 0.6]]))
    moved = {n: TaskFrame(g.to_world(f.origin), g.rotation @ f.rotation) for n, f in frames.items()}
    shifted = model.fuse(moved, [0, 1], [2, 3])
    np.testing.assert_allclose(shifted.means[:, :2], g.to_world(world.means[:, :2]), atol=1e-10)
    np.testing.assert_allclose(shifted.means[:, 2:], world.means[:, 2:] @ g.rotation.T, atol=1e-10)
    # The goal is the same product of the frames' goal Gaussians.
    goal, goal_cov, per_frame, per_frame_prec = model.fuse_goal(frames, [0, 1], [2, 3])
    as_states = TPHMM.from_params(model.priors[:1] / model.priors[:1], np.ones((1, 1)), model.goal_means[None],
                                  model.goal_covs[None], frame_names=model.frame_names)
    expected_mean, expected_cov = direct_product(as_states, frames)
    np.testing.assert_allclose(goal, expected_mean[0], atol=1e-10)
    np.testing.assert_allclose(goal_cov, expected_cov[0], rtol=1e-8, atol=1e-16)
    assert per_frame.shape == (2, 4) and per_frame_prec.shape == (2, 4, 4)
    name, distance, spreads = model.goal_conflict(frames, [0, 1], [2, 3])
    assert name == "B" and distance == pytest.approx(np.linalg.norm(goal[:2] - per_frame[1, :2]))


def test_from_params_round_trip_and_frame_model():
    framed, _ = framed_data(seed=5)
    model = TPHMM(4).fit(framed)
    copy = TPHMM.from_params(model.priors, model.trans, model.means, model.covs, frame_names=model.frame_names,
                             finals=model.finals, goal_means=model.goal_means, goal_covs=model.goal_covs)
    assert copy.score(framed) == model.score(framed)
    reordered = {"B": framed["B"], "A": framed["A"]}  # a mapping is taken in the model's order
    assert copy.score(reordered) == model.score(framed)
    b = copy.frame_model("B")
    np.testing.assert_array_equal(b.means, model.means[:, 1])
    with pytest.raises(ValueError, match="no frame 'C'"):
        copy.frame_model("C")


@pytest.mark.parametrize("change, message", [
    (dict(means=np.zeros((4, 2))), "expected \\(K, F, D\\)"),
    (dict(frame_names=("A",)), "must name the F = 2 frames"),
    (dict(frame_names=("A", "A")), "must name the F = 2 frames"),
    (dict(covs=np.zeros((4, 2, 4, 4))), "covs in frame 'A'.*not positive definite"),
    (dict(goal_means=np.zeros((2, 4))), "together"),
    (dict(trans=np.ones((4, 4))), "sum to 1"),
])
def test_from_params_says_what_is_wrong(change, message):
    framed, _ = framed_data(seed=6)
    model = TPHMM(4).fit(framed)
    params = dict(priors=model.priors, trans=model.trans, means=model.means, covs=model.covs,
                  frame_names=model.frame_names)
    params.update(change)
    with pytest.raises(ValueError, match=message):
        TPHMM.from_params(**params)


def test_demonstrations_that_differ_between_frames_are_rejected():
    framed, _ = framed_data(seed=7)
    with pytest.raises(ValueError, match="every frame must see the same demonstrations"):
        TPHMM(3).fit({"A": framed["A"], "B": framed["B"][1:] + framed["B"][:1]})
    with pytest.raises(ValueError, match="per frame"):
        TPHMM(3).fit(framed["A"])
    model = TPHMM(3).fit(framed)
    with pytest.raises(ValueError, match="frames \\['A', 'C'\\]"):
        model.score({"A": framed["A"], "C": framed["B"]})
    with pytest.raises(ValueError, match="no pose given for frame"):
        model.fuse({"A": TaskFrame.identity(2)}, [0, 1], [2, 3])
    with pytest.raises(ValueError, match="fit it first"):
        TPHMM(3).score(framed)


def test_bic_counts_every_frames_parameters():
    framed, _ = framed_data(seed=8)
    model = TPHMM(4).fit(framed)
    n = sum(len(d) for d in framed["A"])
    k, f, d = 4, 2, 4
    n_params = (k - 1) + k * (k - 1) + k * f * (d + d * (d + 1) // 2)
    assert model.n_parameters == n_params
    assert model.bic(framed) == pytest.approx(-2 * model.score(framed) + n_params * np.log(n), rel=1e-12)


@pytest.mark.parametrize("offset_scale", [1.0, 1.5])
def test_lqr_reproduction_passes_the_via_and_ends_on_the_moved_landmark(offset_scale):
    framed, _ = framed_data(6, seed=9, n=300)  # demonstrations of 3 s, as in the issue
    model = TPHMM(8).fit(framed)
    rng = np.random.default_rng(10)
    for _ in range(3):
        layout = landmark_layout(rng)
        centre = {"A": np.array([0.3, 0.2]), "B": np.array([0.6, -0.1])}
        frames = {n: TaskFrame(centre[n] + offset_scale * (o - centre[n]), r) for n, (o, r) in layout.items()}
        rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, frames=frames, controller="lqr")
        out = rep.rollout(rng.normal(0, 0.02, 2), 450)
        assert np.linalg.norm(out.x - frames["A"].origin, axis=1).min() < 0.02
        assert np.linalg.norm(out.x[-1] - frames["B"].origin) < 0.02
        assert np.linalg.norm(out.dx[-1]) < 0.005 and out.message is None


def test_reproducer_with_a_tp_model_needs_the_frames():
    framed, _ = framed_data(seed=11)
    model = TPHMM(4).fit(framed)
    with pytest.raises(ValueError, match="needs the landmarks' poses"):
        Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)
    frames = {n: TaskFrame.identity(2) for n in "AB"}
    assert Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, frames=frames).controller == "lqr"
    # The paper's controller runs on the fused states too (a plain world HMM).
    rep = Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, start_offset=False, frames=frames,
                     controller="extended")
    assert rep.rollout(np.zeros(2), 10).x.shape == (11, 2)


def test_kmeans_init_left_to_right_and_continuing_from_params():
    framed, _ = framed_data(seed=12)
    km = TPHMM(4, init="kmeans").fit(framed)
    assert np.all(np.isfinite(km.means)) and np.isfinite(km.score(framed))
    ltr = TPHMM(4, left_to_right=True).fit(framed)
    assert np.all(np.tril(ltr.trans, -1) == 0) and np.all(np.triu(ltr.trans, 2) == 0)
    before = ltr.score(framed)
    more = TPHMM.from_params(ltr.priors, ltr.trans, ltr.means, ltr.covs, frame_names=ltr.frame_names,
                             init="params", max_iter=3, tol=-np.inf).fit(framed)
    assert more.n_iter_ == 3 and more.score(framed) >= before - 1e-6 * abs(before)
    with pytest.raises(ValueError, match="n_states"):
        TPHMM(0).fit(framed)
