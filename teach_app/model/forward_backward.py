"""Scaled forward-backward for many sequences at once.

All sequences (padded to a common length) and both passes advance together: the backward pass
runs on the reversed sequences in the same form as the forward one, so every time step is two
numpy calls on a ``(2, M, K)`` block, whatever the number of demonstrations. The vectors are
renormalised every few steps rather than every step, keeping the log of what was divided out
(the log-likelihood); a block whose scale fell too low is recomputed with renormalisation at
every step, so no sequence length or distance underflows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Entries of a row-normalised product, of a transition matrix or of a scaled emission below
#: this are set to zero: they cannot matter at float64 precision, and products of three of them
#: would otherwise decay into subnormal numbers, which make every matmul ~10x slower.
FLUSH = 1e-100


@dataclass
class Batch:
    """Sequences of different lengths packed for batched recursions, time first.

    ``lengths (M,)``; ``index (L, M)`` maps (step, sequence) to a row of the concatenated
    samples, ``reverse (L, M)`` does the same with every sequence read backwards from its last
    sample; both hold ``N`` (one past the last row) past a sequence's end. ``valid (L, M)``.
    """

    lengths: np.ndarray
    index: np.ndarray
    reverse: np.ndarray
    valid: np.ndarray

    @classmethod
    def from_lengths(cls, lengths: np.ndarray) -> Batch:
        lengths = np.asarray(lengths, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        steps = np.arange(lengths.max())[:, None]
        valid = steps < lengths[None]
        end = lengths.sum()
        index = np.where(valid, starts[None] + steps, end)
        reverse = np.where(valid, starts[None] + lengths[None] - 1 - steps, end)
        return cls(lengths, index, reverse, valid)


#: Steps between renormalisations. A scale can only underflow within a block if each of its
#: steps loses a factor of about 1e-31, which a detected fallback then handles.
RENORMALISE_EVERY = 8
_LOW = 1e-250


def _recurse(v0: np.ndarray, trans: np.ndarray, b: np.ndarray, every: int = RENORMALISE_EVERY
             ) -> tuple[np.ndarray, np.ndarray]:
    """``v_t ~ (v_{t-1} @ trans_g) * b_t`` for every sequence of every group ``g``.

    ``v0 (G, M, K)``, ``trans (G, K, K)``, ``b (L, G, M, K) >= 0`` (time first; ``b[0]``
    unused). Returns ``v (L, G, M, K)``, renormalised at the end of every block of ``every``
    steps, and ``log_scale (L, G, M)``: the log of what was divided out at each step, so that
    the unnormalised value at step t is ``v_t exp(sum_{s <= t} log_scale_s)``. A block whose
    scale fell below ``_LOW`` where it had not been zero is recomputed renormalising at every
    step, so only that block pays for it.
    """
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        v = np.empty(b.shape)
        log_scale = np.zeros(b.shape[:-1])
        v[0] = v0
        start, last = 0, len(b) - 1
        while start < last:
            stop = min(start + every, last)
            for t in range(start + 1, stop + 1):
                np.matmul(v[t - 1], trans, out=v[t])
                v[t] *= b[t]
            total = v[stop].sum(-1)
            if total.min() < _LOW and np.any((total < _LOW) & (v[start].sum(-1) > 0)):
                for t in range(start + 1, stop + 1):
                    np.matmul(v[t - 1], trans, out=v[t])
                    v[t] *= b[t]
                    log_scale[t] = _renormalise(v[t])
            else:
                log_scale[stop] = _renormalise(v[stop], total)
            start = stop
    return v, log_scale


def _renormalise(row: np.ndarray, total: np.ndarray | None = None) -> np.ndarray:
    """Divide ``row (..., K)`` by its sums in place; returns their logs."""
    total = row.sum(-1) if total is None else total
    row /= np.where(total > 0, total, 1.0)[..., None]
    # What is negligible against its row would otherwise decay into subnormal floats.
    np.putmask(row, row < FLUSH, 0.0)
    return np.log(total)


@dataclass
class Posteriors:
    """E-step results over concatenated samples: ``gamma (N, K)``, ``xi_sum (K, K)``,
    ``first (M, K)`` and ``last (M, K)`` (gamma at the first and last sample of each
    sequence) and ``log_likelihood (M,)``."""

    gamma: np.ndarray
    xi_sum: np.ndarray
    first: np.ndarray
    last: np.ndarray
    log_likelihood: np.ndarray


def _scaled_emissions(log_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``b (N + 1, K)`` with the best state at 1 for every sample, and a last row of ones for
    the padding past each sequence's end; the log offsets ``(N,)`` removed to get there."""
    # Reduced over the long axis: numpy is ~40x slower reducing a short last axis.
    offset = np.ascontiguousarray(log_b.T).max(0)
    b = np.ones((len(log_b) + 1, log_b.shape[1]))
    np.exp(log_b - offset[:, None], out=b[:-1])
    np.putmask(b, b < FLUSH, 0.0)
    return b, offset


def _flushed(trans: np.ndarray) -> np.ndarray:
    return np.where(trans < FLUSH, 0.0, trans)


def _log_likelihood(v: np.ndarray, log_scale: np.ndarray, offset: np.ndarray, batch: Batch) -> np.ndarray:
    """Per sequence: what was divided out up to its last step, plus what is left there, plus the
    emissions' offsets. ``v (L, M, K)`` and ``log_scale (L, M)`` of the forward pass."""
    m = np.arange(len(batch.lengths))
    end = batch.lengths - 1
    kept = np.cumsum(log_scale, axis=0)[end, m]
    with np.errstate(divide="ignore"):
        left = np.log(v[end, m].sum(-1))
    return kept + left + np.add.reduceat(offset, np.concatenate([[0], np.cumsum(batch.lengths)[:-1]]))


def forward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch
            ) -> tuple[np.ndarray, np.ndarray]:
    """Forward variables ``(L, M, K)`` (each step's row summing to one) and the log-likelihood
    of every sequence ``(M,)`` for emission log-densities ``log_b (N, K)`` of ``batch``."""
    b, offset = _scaled_emissions(log_b)
    bt = b[batch.index][:, None]
    v, log_scale = _recurse((priors * bt[0, 0])[None], _flushed(trans)[None], bt)
    alpha, log_scale = v[:, 0], log_scale[:, 0]
    log_lik = _log_likelihood(alpha, log_scale, offset, batch)
    with np.errstate(invalid="ignore"):
        alpha = alpha / (alpha @ np.ones(alpha.shape[-1]))[..., None]
    return alpha, log_lik


def forward_backward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch) -> Posteriors:
    """Posteriors for emission log-densities ``log_b (N, K)`` of the sequences in ``batch``."""
    b, offset = _scaled_emissions(log_b)
    k = len(trans)
    # Backward, on every sequence reversed (all start at their last sample), for
    # u_t = beta_t * b_t: u_t = (u_{t+1} A^T) * b_t has the forward form with A^T, so both
    # passes run as one batch of the same recursion.
    bt = np.stack([b[batch.index], b[batch.reverse]], axis=1)   # (L, 2, M, K)
    v0 = np.stack([priors * bt[0, 0], bt[0, 1]])
    flushed = _flushed(trans)
    v, log_scale = _recurse(v0, np.stack([flushed, flushed.T]), bt)
    alpha = v[:, 0]
    # The backward values back in forward time: u at step t of sequence m sits at reversed
    # step T_m - 1 - t (the padding past the end reads a row of ones).
    back = np.concatenate([v[:, 1], np.ones((1,) + v.shape[2:])])
    rev_step = np.where(batch.valid, batch.lengths[None] - 1 - np.arange(len(v))[:, None], len(v))
    u = back[rev_step, np.arange(v.shape[2])[None]]

    tiny = np.finfo(float).tiny
    predicted = np.empty_like(alpha)
    predicted[0] = priors
    np.matmul(alpha[:-1], trans, out=predicted[1:])
    # gamma_t ~ predicted_t * b_t * beta_t = predicted_t * u_t, and
    # xi_t(i, j) ~ alpha_{t-1}(i) a_ij b_t(j) beta_t(j) = alpha_{t-1}(i) a_ij u_t(j),
    # both normalised by the same sum at every t (the renormalisations cancel).
    gamma = predicted * u
    scale = np.where(batch.valid, 1.0 / np.maximum(gamma @ np.ones(k), tiny), 0.0)
    gamma *= scale[..., None]
    xi_sum = trans * ((alpha[:-1] * scale[1:, :, None]).reshape(-1, k).T @ u[1:].reshape(-1, k))
    log_lik = _log_likelihood(alpha, log_scale[:, 0], offset, batch)
    rows = np.empty((len(log_b), k))
    rows[batch.index[batch.valid]] = gamma[batch.valid]
    m = np.arange(len(batch.lengths))
    return Posteriors(rows, xi_sum, gamma[0], gamma[batch.lengths - 1, m], log_lik)
