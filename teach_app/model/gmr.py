"""Gaussian Mixture Regression, batched over query points and states."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from teach_app.model.gaussian import log_density, normalise_log, regression


def gmr(means: np.ndarray, covs: np.ndarray, x: np.ndarray, in_dims: Sequence[int], out_dims: Sequence[int],
        *, weights: np.ndarray | None = None, priors: np.ndarray | None = None
        ) -> tuple[np.ndarray, np.ndarray]:
    """Conditional distribution of the output block given ``x (N, I)`` on the input block.

    ``weights (N, K)`` are used as given (e.g. the HMM forward variable); when ``None`` they are
    ``priors_k N(x; mu_k^in, Sigma_k^in)`` normalised (uniform priors when ``None``).
    Returns the mean ``(N, O)`` and the moment-matched covariance ``(N, O, O)`` of the mixture
    of the per-state conditionals.
    """
    means = np.asarray(means, dtype=np.float64)
    covs = np.asarray(covs, dtype=np.float64)
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    in_dims, out_dims = list(in_dims), list(out_dims)
    if x.shape[1] != len(in_dims):
        raise ValueError(f"x has {x.shape[1]} columns but in_dims has {len(in_dims)} entries")
    if weights is None:
        k = len(means)
        log_priors = np.log(np.full(k, 1.0 / k) if priors is None else np.asarray(priors, dtype=np.float64))
        in_covs = covs[:, in_dims][:, :, in_dims]
        weights, _ = normalise_log(log_priors[None] + log_density(x, means[:, in_dims], in_covs))
    else:
        weights = np.asarray(weights, dtype=np.float64).reshape(len(x), len(means))
    a, b, cond = regression(means, covs, in_dims, out_dims)
    state_means = np.einsum("koi,ni->nko", a, x) + b[None]  # (N, K, O)
    mean = np.einsum("nk,nko->no", weights, state_means)
    second = np.einsum("nk,kop->nop", weights, cond) + np.einsum("nk,nko,nkp->nop", weights, state_means, state_means)
    cov = second - np.einsum("no,np->nop", mean, mean)
    return mean, 0.5 * (cov + np.swapaxes(cov, 1, 2))
