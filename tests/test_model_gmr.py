"""GMR and the Gaussian algebra against the gmr library and direct formulas."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from teach_app.model import gmr
from teach_app.model.gaussian import affine, log_density, product, regression

gmr_lib = pytest.importorskip("gmr", reason="gmr (test extra) is the reference")


def random_model(seed: int, k: int = 5, d: int = 6):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(k, d, d))
    covs = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(d)
    priors = rng.random(k)
    return priors / priors.sum(), rng.normal(size=(k, d)), covs, rng


@pytest.mark.parametrize("seed", range(5))
def test_conditional_mean_and_covariance_equal_gmr(seed):
    priors, means, covs, rng = random_model(seed)
    x = rng.normal(size=(7, 3))
    ref = gmr_lib.GMM(len(priors), priors=priors, means=means, covariances=covs)
    mean, cov = gmr(means, covs, x, [0, 1, 2], [3, 4, 5], priors=priors)
    np.testing.assert_allclose(mean, ref.predict(np.array([0, 1, 2]), x), rtol=0, atol=1e-9)
    expected = np.stack([ref.condition(np.array([0, 1, 2]), xi).to_mvn().covariance for xi in x])
    np.testing.assert_allclose(cov, expected, rtol=0, atol=1e-9)


def test_given_weights_give_the_weighted_sum_of_state_regressions():
    priors, means, covs, rng = random_model(7)
    x = rng.normal(size=(4, 2))
    weights = rng.random((4, len(priors)))
    weights /= weights.sum(1, keepdims=True)
    mean, _ = gmr(means, covs, x, [0, 1], [2, 3, 4, 5], weights=weights)
    expected = np.zeros((4, 4))
    for k in range(len(priors)):
        s = covs[k]
        a = s[2:, :2] @ np.linalg.inv(s[:2, :2])
        expected += weights[:, [k]] * (means[k, 2:] + (x - means[k, :2]) @ a.T)
    np.testing.assert_allclose(mean, expected, atol=1e-10)


def test_log_density_regression_product_affine_match_formulas():
    priors, means, covs, rng = random_model(3, k=3, d=4)
    x = rng.normal(size=(6, 4))
    ref = np.array([[multivariate_normal(means[k], covs[k]).logpdf(xi) for k in range(3)] for xi in x])
    np.testing.assert_allclose(log_density(x, means, covs), ref, atol=1e-10)
    a, b, cond = regression(means, covs, [0, 1], [2, 3])
    s = covs[1]
    np.testing.assert_allclose(a[1], s[2:, :2] @ np.linalg.inv(s[:2, :2]), atol=1e-10)
    np.testing.assert_allclose(cond[1], s[2:, 2:] - s[2:, :2] @ np.linalg.inv(s[:2, :2]) @ s[:2, 2:], atol=1e-10)
    mean, cov = product(means, covs)
    precision = sum(np.linalg.inv(c) for c in covs)
    np.testing.assert_allclose(cov, np.linalg.inv(precision), atol=1e-10)
    np.testing.assert_allclose(mean, np.linalg.inv(precision) @ sum(np.linalg.inv(c) @ m for c, m in zip(covs, means)),
                               atol=1e-10)
    rot = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    m2, c2 = affine(means, covs, rot, np.ones(4))
    np.testing.assert_allclose(m2[0], rot @ means[0] + 1, atol=1e-12)
    np.testing.assert_allclose(c2[0], rot @ covs[0] @ rot.T, atol=1e-12)


def test_far_query_gets_finite_weights():
    priors, means, covs, _ = random_model(4)
    mean, cov = gmr(means, covs, np.full((1, 3), 1e4), [0, 1, 2], [3, 4, 5], priors=priors)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))


def test_wrong_input_width_is_rejected():
    priors, means, covs, _ = random_model(5)
    with pytest.raises(ValueError, match="columns"):
        gmr(means, covs, np.zeros((2, 2)), [0, 1, 2], [3, 4, 5])
