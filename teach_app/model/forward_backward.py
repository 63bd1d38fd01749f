"""Scaled forward-backward for many sequences at once.

All sequences (padded to a common length) and both passes advance together: the backward pass
runs on the reversed sequences in the same form as the forward one, so every time step is two
numpy calls on a ``(2, M, K)`` block, whatever the number of demonstrations. The vectors are
renormalised every few steps rather than every step (the log-likelihood is recovered from the
normalised forward variables afterwards); a block whose scale fell too low is recomputed with
renormalisation at every step, so no sequence length or distance underflows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teach_app.model.gaussian import normalise_log

#: Entries of a row-normalised product, of a transition matrix or of a scaled emission below
#: this are set to zero: they cannot matter at float64 precision, and products of three of them
#: would otherwise decay into subnormal numbers, which make every matmul ~10x slower.
FLUSH = 1e-100


@dataclass
class Batch:
    """Sequences of different lengths packed for batched recursions.

    ``lengths (M,)``; ``index (M, L)`` maps (sequence, step) to a row of the concatenated
    samples, or ``-1`` past the end; ``valid (M, L)`` is ``index >= 0``.
    """

    lengths: np.ndarray
    index: np.ndarray
    valid: np.ndarray

    @classmethod
    def from_lengths(cls, lengths: np.ndarray) -> Batch:
        lengths = np.asarray(lengths, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        steps = np.arange(lengths.max())
        valid = steps[None] < lengths[:, None]
        return cls(lengths, np.where(valid, starts[:, None] + steps[None], -1), valid)

    def pad(self, rows: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """``rows (N, ...)`` in concatenated order -> ``(M, L, ...)``, ``fill`` past each end."""
        out = rows[np.maximum(self.index, 0)]
        out[~self.valid] = fill
        return out


#: Steps between renormalisations. A scale can only underflow within a block if each of its
#: steps loses a factor of about 1e-38, which a detected fallback then handles.
RENORMALISE_EVERY = 8
_LOW = 1e-250


def _scan(v0: np.ndarray, trans: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``v_t ~ (v_{t-1} @ trans_g) * b_t`` for every sequence of every group ``g``.

    ``v0 (G, M, K)``, ``trans (G, K, K)``, ``b (L, G, M, K) >= 0`` (time first; ``b[0]``
    unused). Returns ``(L, G, M, K)`` with every ``(g, m, t)`` row summing to one (uniform
    where the path has probability zero).
    """
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        v = _recurse(v0, trans, b, RENORMALISE_EVERY)
        total = v.sum(-1, keepdims=True)
        return np.where(total > 0, v / np.where(total > 0, total, 1.0), 1.0 / v.shape[-1])


def _recurse(v0: np.ndarray, trans: np.ndarray, b: np.ndarray, every: int) -> np.ndarray:
    """The recursion, renormalised at the end of every block of ``every`` steps. A block whose
    scale fell below ``_LOW`` somewhere it had not been zero is recomputed renormalising at
    every step, so only that block pays for it."""
    v = np.empty(b.shape)
    v[0] = v0
    start, last = 0, len(b) - 1
    while start < last:
        stop = min(start + every, last)
        for t in range(start + 1, stop + 1):
            np.matmul(v[t - 1], trans, out=v[t])
            v[t] *= b[t]
        total = v[stop].sum(-1, keepdims=True)
        if total.min() < _LOW and np.any((total < _LOW) & (v[start].sum(-1, keepdims=True) > 0)):
            for t in range(start + 1, stop + 1):
                np.matmul(v[t - 1], trans, out=v[t])
                v[t] *= b[t]
                _renormalise(v[t])
        else:
            _renormalise(v[stop], total)
        start = stop
    return v


def _renormalise(row: np.ndarray, total: np.ndarray | None = None) -> None:
    total = row.sum(-1, keepdims=True) if total is None else total
    row /= np.where(total > 0, total, 1.0)
    # What is negligible against its row would otherwise decay into subnormal floats.
    np.putmask(row, row < FLUSH, 0.0)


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


def _scaled_emissions(log_b: np.ndarray, batch: Batch) -> tuple[np.ndarray, np.ndarray]:
    """``b (M, L, K)`` with the best state at 1 every step (1 past the end) and the log offsets
    ``(M, L)`` removed to get there (0 past the end)."""
    b_log = batch.pad(log_b, fill=0.0)
    offset = b_log.max(-1)
    b = np.exp(b_log - offset[..., None])
    np.putmask(b, b < FLUSH, 0.0)
    return b, offset


def _log_likelihood(predicted: np.ndarray, b: np.ndarray, offset: np.ndarray, batch: Batch) -> np.ndarray:
    # With normalised alphas, the scaling constant of step t is c_t = sum_j predicted_t(j) b_t(j).
    with np.errstate(divide="ignore"):
        return np.where(batch.valid, np.log((predicted * b).sum(-1)) + offset, 0.0).sum(-1)


def _predicted(alpha: np.ndarray, priors: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """``pi`` at t = 0, then ``alpha_{t-1} A``: the state distribution before seeing sample t."""
    out = np.empty_like(alpha)
    out[:, 0] = priors
    np.matmul(alpha[:, :-1], trans, out=out[:, 1:])
    return out


def _flushed(trans: np.ndarray) -> np.ndarray:
    return np.where(trans < FLUSH, 0.0, trans)


def forward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch
            ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised forward variables ``(M, L, K)`` and the log-likelihood of every sequence ``(M,)``
    for emission log-densities ``log_b (N, K)`` of the sequences in ``batch``."""
    b, offset = _scaled_emissions(log_b, batch)
    bt = np.ascontiguousarray(b.transpose(1, 0, 2))[:, None]
    alpha = _scan((priors * b[:, 0])[None], _flushed(trans)[None], bt)[:, 0].transpose(1, 0, 2)
    return alpha, _log_likelihood(_predicted(alpha, priors, trans), b, offset, batch)


def forward_backward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch) -> Posteriors:
    """Posteriors for emission log-densities ``log_b (N, K)`` of the sequences in ``batch``."""
    b, offset = _scaled_emissions(log_b, batch)
    m, length, k = b.shape
    # Backward, on every sequence reversed (all start at their last sample), for
    # u_t = beta_t * b_t: u_t = (u_{t+1} A^T) * b_t has the forward form with A^T, so both
    # passes run as one batch of the same recursion.
    rev = batch.lengths[:, None] - 1 - np.arange(length)[None]
    rev_valid = rev >= 0
    b_rev = np.take_along_axis(b, np.maximum(rev, 0)[..., None], axis=1)
    bt = np.stack([b.transpose(1, 0, 2), b_rev.transpose(1, 0, 2)], axis=1)
    v0 = np.stack([priors * b[:, 0], b_rev[:, 0]])
    flushed = _flushed(trans)
    both = _scan(v0, np.stack([flushed, flushed.T]), bt)
    alpha = np.ascontiguousarray(both[:, 0].transpose(1, 0, 2))
    u = np.ones_like(alpha)
    rows = np.broadcast_to(np.arange(m)[:, None], rev.shape)
    u[rows[rev_valid], rev[rev_valid]] = both[:, 1].transpose(1, 0, 2)[rev_valid]

    tiny = np.finfo(float).tiny
    predicted = _predicted(alpha, priors, trans)
    # gamma_t ~ predicted_t * b_t * beta_t = predicted_t * u_t, and
    # xi_t(i, j) ~ alpha_{t-1}(i) a_ij b_t(j) beta_t(j) = alpha_{t-1}(i) a_ij u_t(j),
    # both normalised by the same sum at every t.
    gamma = predicted * u
    norm = gamma.sum(-1)
    scale = np.where(batch.valid, 1.0 / np.maximum(norm, tiny), 0.0)
    gamma *= scale[..., None]
    xi_sum = trans * ((alpha[:, :-1] * scale[:, 1:, None]).reshape(-1, k).T @ u[:, 1:].reshape(-1, k))
    log_lik = _log_likelihood(predicted, b, offset, batch)
    last = gamma[np.arange(m), batch.lengths - 1]
    return Posteriors(gamma[batch.valid], xi_sum, gamma[:, 0], last, log_lik)
