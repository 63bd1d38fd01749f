"""The HMM against hmmlearn, its invariance to units, and its behaviour on bad data."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.bench._synthetic import reaching
from teach_app.model import HMM, select_n_states
from teach_app.model.selection import REG

hmmlearn = pytest.importorskip("hmmlearn.hmm", reason="hmmlearn (test extra) is the reference")


def random_walks(seed: int = 1, k: int = 5, d: int = 6, m: int = 5) -> tuple[list[np.ndarray], HMM]:
    rng = np.random.default_rng(seed)
    demos = [np.cumsum(rng.normal(size=(120 + int(rng.integers(-30, 30)), d)), 0) * 0.1 for _ in range(m)]
    return demos, HMM(k).fit(demos)


def reference(model: HMM, n_iter: int = 1):
    ref = hmmlearn.GaussianHMM(
        model.n_states, covariance_type="full", n_iter=n_iter, tol=-np.inf, init_params="", params="stmc",
        covars_prior=0, covars_weight=0, means_weight=0, startprob_prior=1, transmat_prior=1,
        implementation="log")
    ref.startprob_, ref.transmat_ = model.priors.copy(), model.trans.copy()
    ref.means_, ref.covars_ = model.means.copy(), model.covs.copy()
    return ref


def test_score_and_posteriors_equal_hmmlearn():
    demos, fitted = random_walks()
    ref = reference(fitted)
    x, lengths = np.concatenate(demos), [len(d) for d in demos]
    ours = HMM.from_params(fitted.priors, fitted.trans, fitted.means, fitted.covs, reg=0)
    expected = ref.score(x, lengths)
    assert abs(ours.score(demos) - expected) <= 1e-8 * abs(expected)
    np.testing.assert_allclose(np.concatenate(ours.posteriors(demos)), ref.predict_proba(x, lengths), atol=1e-8, rtol=0)


def test_em_step_equals_one_hmmlearn_iteration():
    demos, fitted = random_walks(seed=2)
    # Start from a perturbed model so that the step changes every parameter.
    rng = np.random.default_rng(0)
    trans = fitted.trans + 0.05
    trans /= trans.sum(1, keepdims=True)
    start = HMM.from_params(np.full(fitted.n_states, 1 / fitted.n_states), trans,
                            fitted.means + rng.normal(0, 0.05, fitted.means.shape), fitted.covs * 1.3, reg=0)
    ref = reference(start)
    x, lengths = np.concatenate(demos), [len(d) for d in demos]
    before = ref.score(x, lengths)
    ref.fit(x, lengths)
    log_lik = start.em_step(demos)
    assert abs(log_lik - before) <= 1e-8 * abs(before)
    for ours, theirs in [(start.priors, ref.startprob_), (start.trans, ref.transmat_),
                         (start.means, ref.means_), (start.covs, ref.covars_)]:
        np.testing.assert_allclose(ours, theirs, rtol=1e-8, atol=1e-10)


def test_model_fitted_in_millimetres_is_the_metre_model_scaled():
    demos = reaching(4, seed=3)
    metres = HMM(5).fit(demos)
    millimetres = HMM(5).fit([d * 1000.0 for d in demos])
    assert millimetres.n_iter_ == metres.n_iter_
    np.testing.assert_allclose(millimetres.means, metres.means * 1000.0, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(millimetres.covs, metres.covs * 1e6, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(millimetres.trans, metres.trans, atol=1e-8)


def test_fit_improves_likelihood_monotonically_and_converges():
    demos = reaching(4, seed=4)
    # Plain EM (reg=0) never decreases the likelihood; regularisation added after the M-step
    # may cost a little at the end, which is why the stopping rule looks at the gain.
    model = HMM(6, reg=0.0, max_iter=30).fit(demos)
    ll = np.array(model.log_likelihoods_)
    assert len(ll) >= 2
    assert np.all(np.diff(ll) > -1e-9 * np.abs(ll[1:]))
    model = HMM(6).fit(demos)
    assert model.converged_
    np.testing.assert_allclose(model.trans.sum(1), 1.0)
    assert model.priors.shape == (6,) and model.means.shape == (6, 4) and model.covs.shape == (6, 4, 4)


def test_kmeans_init_and_left_to_right_keep_structure():
    demos = reaching(3, seed=5)
    ltr = HMM(4, left_to_right=True).fit(demos)
    assert np.all(np.tril(ltr.trans, -1) == 0) and np.all(np.triu(ltr.trans, 2) == 0)
    km = HMM(4, init="kmeans").fit(demos)
    assert np.all(np.isfinite(km.means)) and km.score(demos) > -np.inf


def test_bic_sweep_returns_every_candidate_and_the_minimum():
    demos = reaching(4, seed=6)
    best, scores = select_n_states(demos, range(1, 7), criterion="bic")
    assert sorted(scores) == [1, 2, 3, 4, 5, 6]
    assert best.n_states == min(scores, key=scores.get)
    assert scores[best.n_states] == pytest.approx(best.bic(demos))


@pytest.mark.parametrize("criterion", ["heldout", "heldout-reproduction", "bic-effective", "bic-resampled"])
def test_every_criterion_returns_its_curve_and_the_model_of_all_demonstrations(criterion):
    demos = reaching(4, seed=6)
    best, scores = select_n_states(demos, range(1, 7), criterion=criterion)
    assert sorted(scores) == [1, 2, 3, 4, 5, 6] and all(np.isfinite(list(scores.values())))
    assert best.n_states == min(scores, key=scores.get)
    # The chosen K fitted to all demonstrations (as HMM(K, reg=REG).fit(demos) would be: the
    # selection's regularisation).
    np.testing.assert_allclose(best.means, HMM(best.n_states, reg=REG).fit(demos).means, rtol=1e-9, atol=1e-12)
    if criterion != "heldout-reproduction":  # (that one scores rollouts, not evidence)
        # Four smooth reaches at 100 Hz: with HMM's own regularisation the paper's BIC takes
        # more states than these (with the selection's broader REG, held-out states generalise
        # better, and "heldout" takes as many).
        fewer = select_n_states(demos, range(1, 7), criterion=criterion, reg=1e-3)[0].n_states
        assert fewer < select_n_states(demos, range(1, 7), criterion="bic", reg=1e-3)[0].n_states


def test_an_unknown_criterion_says_which_there_are():
    with pytest.raises(ValueError, match="heldout"):
        select_n_states(reaching(2, seed=1), [1, 2], criterion="aic")


@pytest.mark.parametrize("case", ["duplicated", "constant", "too_many_states", "three_samples"])
def test_degenerate_data_fits_or_says_what_to_change(case):
    demos = reaching(3, seed=7)
    k = 4
    if case == "duplicated":
        demos = [demos[0]] * 4
    elif case == "constant":
        demos = [np.hstack([d, np.full((len(d), 1), 0.25)]) for d in demos]
    elif case == "too_many_states":
        demos, k = [demos[0][:5]], 8
    else:
        demos, k = [demos[0][:3]], 1
    try:
        model = HMM(k).fit(demos)
    except ValueError as exc:
        assert any(word in str(exc) for word in ("states", "reg", "demonstrations")), str(exc)
        return
    for name in ("priors", "trans", "means", "covs"):
        assert np.all(np.isfinite(getattr(model, name))), name
    assert np.isfinite(model.score(demos))


def test_too_many_states_is_rejected_with_advice():
    with pytest.raises(ValueError, match="fewer states"):
        HMM(8).fit([reaching(1)[0][:5]])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_and_inf_are_rejected(bad):
    demos = reaching(2, seed=8)
    demos[1][10, 2] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        HMM(3).fit(demos)


def test_reg_zero_is_accepted_and_far_samples_keep_finite_posteriors():
    demos = reaching(4, seed=9)
    model = HMM(4, reg=0.0).fit(demos)
    far = demos[0].copy()
    far[50] += 100.0 * np.sqrt(np.diagonal(model.covs, axis1=1, axis2=2)).max(0)
    gamma = model.posteriors([far])[0]
    assert np.all(np.isfinite(gamma))
    np.testing.assert_allclose(gamma.sum(1), 1.0)


def test_far_outliers_score_and_posteriors_equal_hmmlearn():
    # Six consecutive samples 40 standard deviations away from every state.
    demos, fitted = random_walks(seed=4)
    far = demos[0].copy()
    far[40:46] += 40.0 * np.sqrt(np.diagonal(fitted.covs, axis1=1, axis2=2)).max(0)
    ours = HMM.from_params(fitted.priors, fitted.trans, fitted.means, fitted.covs, reg=0)
    ref = reference(fitted)
    expected = ref.score(far, [len(far)])
    assert abs(ours.score([far]) - expected) <= 1e-8 * abs(expected)
    np.testing.assert_allclose(ours.posteriors([far])[0], ref.predict_proba(far, [len(far)]), atol=1e-8, rtol=0)


def test_block_whose_scale_underflows_is_recomputed_step_by_step(monkeypatch):
    # A left-to-right chain (hard zeros) already in state 3 meets 12 samples that earlier,
    # unreachable states explain far better: every step loses ~1e-55, so an 8-step block falls
    # below 1e-250 and must be redone step by step; the result equals hmmlearn's log-space pass.
    from teach_app.model import _forward_backward as forward_backward
    from teach_app.model.gaussian import log_density

    demos = reaching(4, seed=3)
    model = HMM(5, left_to_right=True).fit(demos)
    seq = demos[0].copy()
    t0 = int(np.argmax(model.posteriors([seq])[0][:, 3] > 0.9))
    for lam in np.linspace(0, 1, 401):
        x = (1 - lam) * seq[t0] + lam * model.means[0]
        log_b = log_density(x[None], model.means, model.covs)[0]
        # States 0 and 1 explain it best, but the chain can no longer go back to them.
        if np.argmax(log_b) < 2 and -200 < log_b[2:].max() - log_b.max() < -120:
            break
    else:
        pytest.fail("no sample with the wanted likelihood gap")
    seq[t0:t0 + 12] = x
    redone = []
    original = forward_backward._renormalise
    monkeypatch.setattr(forward_backward, "_renormalise",
                        lambda row: (redone.append(row.shape), original(row))[1])
    ours = HMM.from_params(model.priors, model.trans, model.means, model.covs).score([seq])
    assert any(redone), "the test data did not exercise the step-by-step recomputation"
    ref = reference(model)
    expected = ref.score(seq, [len(seq)])
    assert abs(ours - expected) <= 1e-8 * abs(expected)


def _log_space_reference(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, lengths) -> tuple:
    """Plain per-sequence forward-backward in log space: gamma (N, K), xi summed (K, K), log L (M,)."""
    from scipy.special import logsumexp

    with np.errstate(divide="ignore"):
        log_a, log_pi = np.log(trans), np.log(priors)
    gammas, xi, lls, start = [], np.zeros_like(trans), [], 0
    for n in lengths:
        lb = log_b[start:start + n]
        start += n
        la, lbeta = np.empty_like(lb), np.zeros_like(lb)
        la[0] = log_pi + lb[0]
        for t in range(1, n):
            la[t] = logsumexp(la[t - 1][:, None] + log_a, axis=0) + lb[t]
        for t in range(n - 2, -1, -1):
            lbeta[t] = logsumexp(log_a + (lb[t + 1] + lbeta[t + 1])[None], axis=1)
        ll = logsumexp(la[-1])
        gammas.append(np.exp(la + lbeta - ll))
        for t in range(1, n):
            xi += np.exp(la[t - 1][:, None] + log_a + (lb[t] + lbeta[t])[None] - ll)
        lls.append(ll)
    return np.concatenate(gammas), xi, np.array(lls)


@pytest.mark.parametrize("left_to_right", [False, True])
def test_batched_recursion_equals_plain_log_space_pass(left_to_right):
    # Lengths around the renormalisation blocks (32 steps), shorter ones, and a single sample;
    # emissions spread over 150 nats so that values decay far below their rows (the floor).
    from teach_app.model._forward_backward import RENORMALISE_EVERY, Batch, forward, forward_backward

    rng = np.random.default_rng(11)
    k = 5
    lengths = [1, 2, RENORMALISE_EVERY - 1, RENORMALISE_EVERY, RENORMALISE_EVERY + 1,
               2 * RENORMALISE_EVERY + 3, 150]
    log_b = -150.0 * rng.random((sum(lengths), k)) ** 3
    trans = rng.random((k, k)) + np.eye(k) * 3
    priors = rng.random(k)
    if left_to_right:
        trans *= np.eye(k) + np.eye(k, k=1)
        priors = np.eye(k)[0]
    trans /= trans.sum(1, keepdims=True)
    priors /= priors.sum()
    batch = Batch.from_lengths(np.array(lengths))
    post = forward_backward(log_b, priors, trans, batch)
    gamma, xi, ll = _log_space_reference(log_b, priors, trans, lengths)
    np.testing.assert_allclose(post.log_likelihood, ll, rtol=1e-12)
    np.testing.assert_allclose(post.gamma, gamma, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(post.xi_sum, xi, rtol=1e-10, atol=1e-12)
    if left_to_right:
        assert np.all(post.xi_sum[trans == 0] == 0)
    alpha, ll_forward = forward(log_b, priors, trans, batch)
    np.testing.assert_allclose(ll_forward, ll, rtol=1e-12)
    np.testing.assert_allclose(alpha.sum(-1)[batch.valid], 1.0, rtol=1e-12)


def test_impossible_sequence_stays_impossible_and_leaves_the_others_exact():
    # Left-to-right from state 0; the second sequence starts where only state 2 has any
    # density: it has probability zero (the floor must not revive it), the others are exact.
    from teach_app.model._forward_backward import Batch, forward, forward_backward

    rng = np.random.default_rng(12)
    k, lengths = 3, [40, 70, 5]
    log_b = -20.0 * rng.random((sum(lengths), k))
    log_b[40:45, :2] = -np.inf
    trans = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.0, 0.0, 1.0]])
    priors = np.eye(k)[0]
    batch = Batch.from_lengths(np.array(lengths))
    post = forward_backward(log_b, priors, trans, batch)
    alpha, ll = forward(log_b, priors, trans, batch)
    assert ll[1] == -np.inf and post.log_likelihood[1] == -np.inf
    # Its forward rows are zero over zero (as forward() says); the others sum to one.
    assert np.all(np.isnan(alpha[:lengths[1], 1]))
    np.testing.assert_allclose(alpha.sum(-1)[:, [0, 2]][batch.valid[:, [0, 2]]], 1.0, rtol=1e-12)
    assert np.all(post.gamma[40:110] == 0)
    keep = np.r_[0:40, 110:115]
    gamma, xi, ref_ll = _log_space_reference(log_b[keep], priors, trans, [40, 5])
    np.testing.assert_allclose(post.xi_sum, xi, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(post.log_likelihood[[0, 2]], ref_ll, rtol=1e-12)
    np.testing.assert_allclose(ll[[0, 2]], ref_ll, rtol=1e-12)
    np.testing.assert_allclose(post.gamma[keep], gamma, rtol=1e-10, atol=1e-13)


def test_distinct_sample_bound_falls_back_to_exact_count():
    from teach_app.model.hmm import _distinct_at_least

    # (2, 0) and (0, 1) project to the same value: the bound says 1, the exact count says 2.
    x = np.array([[2.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    assert _distinct_at_least(x, 2) == 2
    assert _distinct_at_least(x, 3) == 2
    assert _distinct_at_least(np.arange(12.0).reshape(6, 2), 4) >= 4


@pytest.mark.parametrize("block", [None, 200, 37])
def test_feature_products_in_blocks_equal_the_direct_formulas(monkeypatch, block):
    # The densities and the moments run in blocks of samples (OpenBLAS's small-matrix size);
    # with blocks of a few samples, of a part of them, or none, they equal the direct formulas.
    from teach_app.model import _demos as demos_module
    from teach_app.model._demos import DemoSet
    from teach_app.model.gaussian import log_density, precision_cholesky

    if block is not None:
        monkeypatch.setattr(demos_module, "SMALL_PRODUCT", block * 8 * 28)  # K = 8, D = 6: 28 features
    walks, model = random_walks(seed=4, k=8, d=6, m=4)
    data = DemoSet.pack(walks)
    assert len(data.blocks(8)) == (1 if block is None else -(-data.n_samples // block))
    x = np.concatenate(walks)
    np.testing.assert_allclose(data.var, x.var(0), rtol=1e-12)
    log_b = data.log_density(model.means, *precision_cholesky(model.covs))
    np.testing.assert_allclose(log_b, log_density(x, model.means, model.covs), rtol=1e-10, atol=1e-9)
    gamma = np.random.default_rng(5).dirichlet(np.ones(8), size=data.n_samples)
    weight, means, covs = data.moments(gamma)
    np.testing.assert_allclose(weight, gamma.sum(0), rtol=1e-12)
    expected_means = gamma.T @ x / gamma.sum(0)[:, None]
    np.testing.assert_allclose(means, expected_means, rtol=1e-10)
    centred = x[None] - expected_means[:, None]
    expected_covs = np.einsum("nk,knd,kne->kde", gamma, centred, centred) / gamma.sum(0)[:, None, None]
    np.testing.assert_allclose(covs, expected_covs, rtol=1e-9, atol=1e-12)


def test_bic_sweep_takes_a_single_array_and_rejects_empty_input():
    demo = reaching(1, seed=6)[0]
    best, scores = select_n_states(demo, [1, 2], criterion="bic")
    assert sorted(scores) == [1, 2] and best.n_features == demo.shape[1]
    assert best.bic([demo]) == pytest.approx(scores[best.n_states])
    # One demonstration: nothing to hold out; the default falls back to BIC with effective samples.
    assert sorted(select_n_states(demo, [1, 2])[1]) == [1, 2]
    with pytest.raises(ValueError, match="no candidate numbers of states given"):
        select_n_states([demo], [])
    with pytest.raises(ValueError, match="no demonstrations given"):
        select_n_states([], [1, 2])


def test_bic_sweep_hooks_report_reuse_fits_and_cancel():
    demos = reaching(2, seed=6)
    iterations, done = [], {}
    best, scores = select_n_states(demos, [1, 2, 3], criterion="bic", on_iteration=lambda k, i, ll: iterations.append((k, i, ll)),
                                   on_fit=lambda k, model, bic: done.__setitem__(k, (model, bic)))
    assert list(done) == [1, 2, 3] and scores == {k: bic for k, (_, bic) in done.items()}
    assert [i for k, i, _ in iterations if k == 3] == list(range(1, done[3][0].n_iter_ + 1))
    assert all(np.isfinite(ll) for *_, ll in iterations)
    # A K fitted before is taken as it is (not fitted nor reported again); a failed one stays out.
    again = {}
    best2, scores2 = select_n_states(demos, [1, 2, 3], criterion="bic", fitted={2: done[2], 3: ("too few samples", float("nan"))},
                                     on_fit=lambda k, model, bic: again.__setitem__(k, model))
    assert list(again) == [1] and scores2 == {1: scores[1], 2: scores[2]}
    assert best2 is (done[2][0] if scores[2] < scores[1] else again[1])

    class Stop(Exception):
        pass

    def cancel():
        if len(iterations) >= 3:
            raise Stop
    iterations.clear()
    with pytest.raises(Stop):
        select_n_states(demos, [2, 3], on_iteration=lambda k, i, ll: iterations.append(i), cancel=cancel)
    assert iterations == [1, 2, 3]


def test_the_reproduction_criterion_scores_a_model_fitted_before_and_stops_at_the_first_k_that_reproduces():
    demos = reaching(4, seed=6)
    first, scores = select_n_states(demos, range(1, 13))
    k = first.n_states
    assert sorted(scores) == list(range(1, k + 1))  # up from K = 1, stopped at the one that reproduces
    done = {}
    again, scores2 = select_n_states(demos, range(1, 13), fitted={k: (first, first.bic(demos))},
                                     on_fit=lambda kk, model, score: done.__setitem__(kk, model))
    assert again is first and k not in done and scores2 == pytest.approx(scores)  # scored, not fitted again


def test_the_reproduction_search_stops_once_more_states_no_longer_change_its_choice():
    from teach_app.model.selection import SETTLED, SETTLED_WITHIN, enough

    ks = list(range(1, 13))
    scores = {1: 0.9, 2: 0.3, 3: 0.05, 4: 0.027, 5: 0.026, 6: 0.025}
    worst = {k: v * 1.5 for k, v in scores.items()}
    # K = 4 is chosen (within 10 % + 0.005 of the best); 5, 6 and 7 must be scored too.
    assert not enough("reproduction", ks, scores, scores, worst=worst)
    more = {**scores, 7: 0.0255}
    assert enough("reproduction", ks, more, more, worst={**worst, 7: 0.03})
    assert SETTLED == 3 and not enough("bic", ks, more, more, worst={**worst, 7: 0.03})
    # A choice that reproduces badly (two variants' chains of one state each) never stops it.
    far = {k: 0.2 for k in more}
    assert not enough("reproduction", ks, more, far, worst={k: 2 * SETTLED_WITHIN for k in more})
    # Nor does a choice with smaller candidates still to come (a preview's K scored first).
    assert not enough("reproduction", ks, {4, 5, 6, 7}, {k: more[k] for k in (4, 5, 6, 7)}, worst=worst)
    # A K that reproduces every demonstration within PASS stops it once those below are done.
    assert enough("reproduction", ks, {1, 2, 3}, {1: 0.9, 2: 0.3, 3: 0.01}, passed=[3], worst=worst)


def test_hurried_drags_are_searched_to_three_states_past_the_choice():
    from teach_app.bench.fidelity import person_sets
    from teach_app.model.selection import SETTLED

    case = next(c for c in person_sets(0) if c["family"] == "strokes" and c["n"] == 5)
    best, scores = select_n_states(case["demos"], range(1, 13), dt=case["dt"])
    k = best.n_states
    # (A K that passed would have ended the search at itself.)
    assert k + SETTLED <= 12 and sorted(scores) == list(range(1, k + SETTLED + 1)), (k, sorted(scores))


def test_the_reproduction_criterion_refits_a_stalling_candidate_with_more_regularisation():
    # Two unlabelled variants dragged as a person would: some candidates' reproductions stall on
    # the way; each scored model is a plain fit at REG or, where that one stalled, at STALL_REG.
    from teach_app.bench.fidelity import person_sets
    from teach_app.model.selection import SEARCH_MAX_ITER, STALL_REG

    case = next(c for c in person_sets(0) if c["family"] == "two variants" and c["n"] == 5)
    seen = {}
    best, scores = select_n_states(case["demos"], range(1, 9), dt=case["dt"],
                                   on_fit=lambda k, model, score: seen.update({k: model}))
    assert {m.reg for m in seen.values()} <= {REG, STALL_REG} and STALL_REG in {m.reg for m in seen.values()}
    for k, m in seen.items():  # (the search's fits stop early: the model scored is the one returned)
        assert m.n_iter_ <= SEARCH_MAX_ITER
        again = HMM(k, reg=m.reg, max_iter=SEARCH_MAX_ITER).fit(case["demos"])
        np.testing.assert_allclose(m.means, again.means, rtol=1e-9, atol=1e-12)
    assert best is seen[best.n_states]
    # Given the larger regularisation, nothing is refitted.
    given = {}
    select_n_states(case["demos"], [2, 3], dt=case["dt"], reg=STALL_REG,
                    on_fit=lambda k, model, score: given.update({k: model.reg}))
    assert given == {2: STALL_REG, 3: STALL_REG}


def test_from_params_rejects_asymmetric_covariances():
    params = _params()
    params["covs"][2, 0, 1] += 0.5
    with pytest.raises(ValueError, match="covs are not symmetric"):
        HMM.from_params(**params)


@pytest.mark.parametrize("method", ["score", "posteriors", "bic", "em_step"])
def test_unfitted_model_says_to_fit_it_first(method):
    demos = reaching(2, seed=8)
    with pytest.raises(ValueError, match="no parameters yet: fit it first or build it with HMM.from_params"):
        getattr(HMM(3), method)(demos)


@pytest.mark.parametrize("max_iter", [0, -1])
def test_max_iter_below_one_is_rejected(max_iter):
    model = HMM(3, max_iter=max_iter)  # scikit-learn's convention: the constructor only stores
    assert model.max_iter == max_iter and not hasattr(model, "means") and not hasattr(model, "n_iter_")
    with pytest.raises(ValueError, match="max_iter must be at least 1"):
        model.fit(reaching(2, seed=8))
    with pytest.raises(ValueError, match="max_iter must be at least 1"):
        HMM.from_params(**_params(), max_iter=max_iter)


def _params(k: int = 3, d: int = 2) -> dict[str, np.ndarray]:
    return {"priors": np.full(k, 1.0 / k), "trans": np.full((k, k), 1.0 / k),
            "means": np.arange(k * d, dtype=float).reshape(k, d), "covs": np.tile(np.eye(d), (k, 1, 1))}


@pytest.mark.parametrize("name, shape, expected", [
    ("priors", (4,), r"priors has shape \(4,\); expected \(3,\)"),
    ("trans", (3, 2), r"trans has shape \(3, 2\); expected \(3, 3\)"),
    ("covs", (3, 3, 3), r"covs has shape \(3, 3, 3\); expected \(3, 2, 2\)"),
    ("finals", (2,), r"finals has shape \(2,\); expected \(3,\)"),
    ("means", (3, 2, 1), r"means has shape \(3, 2, 1\); expected \(K, D\)"),
])
def test_from_params_names_the_argument_of_the_wrong_shape(name, shape, expected):
    params = _params()
    params[name] = np.full(shape, 1.0 / shape[-1])
    with pytest.raises(ValueError, match=expected):
        HMM.from_params(**params)


def test_from_params_blames_the_given_covariance_not_the_data():
    params = _params()
    params["covs"][1] = [[1.0, 2.0], [2.0, 1.0]]  # symmetric, eigenvalues 3 and -1
    with pytest.raises(ValueError, match=r"given covariance \(covs\) of state 1 is not positive definite") as err:
        HMM.from_params(**params)
    assert "degenerate" not in str(err.value) and "demonstrations" not in str(err.value)
    model = HMM.from_params(**_params())  # the same parameters, positive definite, are accepted
    assert model.covs.shape == (3, 2, 2) and model.priors.shape == (3,)


def test_ends_are_where_the_demonstrations_end_and_travel_with_a_frame():
    from teach_app.model import TaskFrame

    demos = reaching(4, seed=11)
    model = HMM(8).fit(demos)
    last = np.array([d[-1] for d in demos])
    gamma = np.array([g[-1] for g in model.posteriors(demos)])  # (M, K) at the last samples
    # Per state, the last samples weighted by the posterior there (one E-step later than the
    # fit's, so to the convergence tolerance); the state's mean where none ended.
    ended = gamma.sum(0) > 1e-3
    np.testing.assert_allclose(model.ends[ended], (gamma.T @ last)[ended] / gamma.sum(0)[ended, None], atol=1e-5)
    final = int(np.argmax(model.finals))
    np.testing.assert_allclose(model.ends[final], last.mean(0), atol=1e-6)  # every reach ends at the origin
    assert np.linalg.norm(model.means[final, :2] - last.mean(0)[:2]) > 1e-3   # where the state's mean is not
    frame = TaskFrame(np.array([1.0, 2.0]), np.array([[0.0, -1.0], [1.0, 0.0]]))
    world = frame.model_to_world(model, [0, 1], [2, 3])
    np.testing.assert_allclose(world.ends[:, :2], frame.to_world(model.ends[:, :2]), atol=1e-12)
    np.testing.assert_allclose(world.ends[:, 2:], model.ends[:, 2:] @ frame.rotation.T, atol=1e-12)
    with pytest.raises(ValueError, match="ends has shape"):
        HMM.from_params(model.priors, model.trans, model.means, model.covs, ends=model.ends[:, :2])
    assert HMM.from_params(model.priors, model.trans, model.means, model.covs).ends is None
