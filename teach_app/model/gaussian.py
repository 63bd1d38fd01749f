"""Gaussian algebra, vectorised over samples and states.

Every density goes through a Cholesky factor; no ``inv`` or ``det`` of a covariance is formed.
Shapes: ``N`` samples, ``K`` states, ``D`` dimensions, ``I``/``O`` input/output blocks.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dtrtri as _trtri

LOG_2PI = float(np.log(2.0 * np.pi))


#: What :func:`cholesky` advises by default: its covariances were estimated from data.
_DATA_ADVICE = ("the data in that state is degenerate (a constant coordinate or too few distinct "
                "samples); use more demonstrations, fewer states, or a larger `reg`")


def cholesky(covs: np.ndarray, *, what: str = "covariance", advice: str = _DATA_ADVICE) -> np.ndarray:
    """Lower Cholesky factors of ``covs (K, D, D)``; a ``ValueError`` names the failing state:
    "``{what}`` of state i is not positive definite: ``{advice}``" (by default, advice for
    covariances estimated from demonstrations)."""
    try:
        return np.linalg.cholesky(covs)
    except np.linalg.LinAlgError:
        for i, cov in enumerate(np.asarray(covs).reshape(-1, *covs.shape[-2:])):
            if not np.all(np.isfinite(cov)) or np.linalg.eigvalsh(cov)[0] <= 0:
                raise ValueError(f"{what} of state {i} is not positive definite: {advice}") from None
        raise


def precision_cholesky(covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upper factors ``U (K, D, D)`` with ``U U^T = Sigma^-1`` and ``log|U| (K,)``.

    ``||(x - mu) U||^2`` is the Mahalanobis distance, so a density costs one matmul per state.
    """
    chol = cholesky(covs)
    # U = L^-T: the triangular inverse of the factor (LAPACK trtri, a state at a time: twice
    # as fast as one batched general solve for the sizes here), not an inverse of the covariance.
    flat = chol.reshape(-1, *chol.shape[-2:])
    inverse = np.empty_like(flat)
    for i, factor in enumerate(flat):
        inverse[i] = _trtri(factor, lower=1)[0]
    prec = np.swapaxes(inverse.reshape(chol.shape), -1, -2)
    log_det = -np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)
    return prec, log_det


def log_density(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """``log N(x_n; mu_k, Sigma_k)`` as ``(N, K)`` for ``x (N, D)``, ``means (K, D)``, ``covs (K, D, D)``."""
    prec, log_det = precision_cholesky(covs)
    return log_density_prec(x, means, prec, log_det)


def log_density_prec(x: np.ndarray, means: np.ndarray, prec: np.ndarray, log_det: np.ndarray) -> np.ndarray:
    """:func:`log_density` from precomputed :func:`precision_cholesky` factors."""
    k, d = means.shape
    # (x - mu) U = x U - mu U: one matmul over all samples and states.
    z = x @ prec.transpose(1, 0, 2).reshape(d, k * d) - np.einsum("kd,kde->ke", means, prec).reshape(k * d)
    z = z.reshape(len(x), k, d)
    return -0.5 * np.einsum("nke,nke->nk", z, z) + log_det[None] - 0.5 * d * LOG_2PI


def normalise_log(log_w: np.ndarray, axis: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """Weights ``exp(log_w)`` normalised along ``axis``, and the log of the normaliser.

    Works for any magnitude of ``log_w`` (a sample 100 standard deviations away included);
    a row that is ``-inf`` everywhere becomes uniform rather than NaN.
    """
    top = np.max(log_w, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    w = np.exp(log_w - top)
    total = w.sum(axis=axis, keepdims=True)
    empty = total <= 0
    w = np.where(empty, 1.0 / log_w.shape[axis], w / np.where(empty, 1.0, total))
    return w, np.squeeze(np.log(np.where(empty, 0.0, total)) + top, axis=axis)


def regression(means: np.ndarray, covs: np.ndarray, in_dims: Sequence[int], out_dims: Sequence[int]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-state linear regression of the output block on the input block.

    Returns ``A (K, O, I)``, ``b (K, O)`` and ``cond_cov (K, O, O)`` such that
    ``E[out | in = x] = A_k x + b_k`` and ``Cov[out | in] = cond_cov_k`` for state ``k``:
    ``A = Sigma_oi Sigma_ii^-1``, ``b = mu_o - A mu_i``, ``cond = Sigma_oo - A Sigma_io``.
    """
    i, o = list(in_dims), list(out_dims)
    s_ii = covs[:, i][:, :, i]
    s_oi = covs[:, o][:, :, i]
    s_oo = covs[:, o][:, :, o]
    a = np.empty((len(covs), len(o), len(i)))
    for k in range(len(covs)):
        factor = cho_factor(s_ii[k], lower=True)
        a[k] = cho_solve(factor, s_oi[k].T).T
    b = means[:, o] - np.einsum("koi,ki->ko", a, means[:, i])
    cond = s_oo - np.einsum("koi,kpi->kop", a, s_oi)
    return a, b, 0.5 * (cond + np.swapaxes(cond, -1, -2))


def condition(means: np.ndarray, covs: np.ndarray, x: np.ndarray, in_dims: Sequence[int],
              out_dims: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Conditional means ``(N, K, O)`` and covariances ``(K, O, O)`` of every state given ``x (N, I)``."""
    a, b, cond = regression(means, covs, in_dims, out_dims)
    return np.einsum("koi,ni->nko", a, x) + b[None], cond


def product(means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Product of Gaussians ``means (..., F, D)``, ``covs (..., F, D, D)`` over the ``F`` axis.

    Precisions add; the result is ``(mean (..., D), cov (..., D, D))``. Batched over leading axes.
    """
    eye = np.broadcast_to(np.eye(means.shape[-1]), covs.shape)
    # This small D x D solve is the one factorisation a control step is allowed (docs/method.md).
    prec = np.linalg.solve(covs, eye)
    total = prec.sum(-3)
    info = np.einsum("...fde,...fe->...d", prec, means)
    cov = np.linalg.solve(total, eye[..., 0, :, :])
    mean = np.einsum("...de,...e->...d", cov, info)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def affine(means: np.ndarray, covs: np.ndarray, rotation: np.ndarray, offset: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Gaussians under ``y = R x + t``: means ``R mu + t``, covariances ``R Sigma R^T``."""
    return means @ rotation.T + offset, rotation @ covs @ rotation.T
