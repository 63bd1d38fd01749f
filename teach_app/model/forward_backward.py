"""Scaled forward-backward for many sequences at once.

All sequences (padded to a common length) and both passes advance together: the backward pass
runs on the reversed sequences in the same form as the forward one, side by side with it, so
every time step is two numpy calls (a 2-D ``dot`` and a multiply) on one ``(M, 2K)`` block,
whatever the number of demonstrations. The vectors are
renormalised every few steps rather than every step, keeping the log of what was divided out
(the log-likelihood); a block whose scale fell too low is recomputed with renormalisation at
every step, so no sequence length or distance underflows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    Derived: ``starts (M,)`` first row of every sequence, ``both (L, M, 2)`` the two indices
    side by side (one gather fills both passes), ``rows (2, N)`` where every sample's forward
    and backward values sit in the flattened ``(L, M, 2)`` recursion.
    """

    lengths: np.ndarray
    index: np.ndarray
    reverse: np.ndarray
    valid: np.ndarray
    starts: np.ndarray = field(init=False, repr=False)
    both: np.ndarray = field(init=False, repr=False)
    rows: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        lengths = np.asarray(self.lengths, dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.both = np.stack([self.index, self.reverse], axis=-1)
        m = len(lengths)
        seq = np.repeat(np.arange(m), lengths)
        step = np.arange(lengths.sum()) - self.starts[seq]
        self.rows = np.stack([(step * m + seq) * 2, ((lengths[seq] - 1 - step) * m + seq) * 2 + 1])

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
#: steps loses a factor of about 1e-15, which a detected fallback then handles.
RENORMALISE_EVERY = 16
_LOW = 1e-250
#: Rows are renormalised to sum to this rather than to one: an entry then has ~500 orders of
#: magnitude below its row before it becomes a subnormal float (which makes every later
#: matmul ~10x slower), and a backward row, which can grow by up to K per step, stays far
#: from overflow.
SCALE = 1e200


def _recurse(v0: np.ndarray, trans: np.ndarray, b: np.ndarray, groups: int = 1,
             every: int = RENORMALISE_EVERY) -> tuple[np.ndarray, np.ndarray]:
    """``v_t ~ (v_{t-1} @ trans) * b_t`` for every sequence, ``groups`` recursions side by side.

    ``v0 (M, G K)``, ``trans (G K, G K)`` block diagonal (one ``K x K`` block per group),
    ``b (L, M, G K) >= 0`` (time first; ``b[0]`` unused). One step of all groups and sequences
    is then one 2-D ``dot`` and one multiply, the fewest numpy calls there can be. Returns
    ``v (L, M, G K)``, each group's row renormalised to sum to :data:`SCALE` at the end of
    every block of ``every`` steps, and ``log_scale (L, M, G)``: the log of what was divided
    out at each step, so that the unnormalised value at step t is
    ``v_t exp(sum_{s <= t} log_scale_s)``. A block whose scale fell below ``_LOW`` where it had
    not been zero is recomputed renormalising at every step, so only that block pays for it.
    """
    n_steps, m, width = b.shape
    shape = (m, groups, width // groups)
    v = np.empty(b.shape)
    np.multiply(v0, SCALE, out=v[0])
    divisor = np.ones((n_steps, m, groups))
    divisor[0] = 1.0 / SCALE
    # Row sums of every group, divided by SCALE, in one dot.
    sums = np.kron(np.eye(groups), np.full((width // groups, 1), 1.0 / SCALE))
    tiny = np.finfo(float).tiny
    # Views made once: `v[t]` in the loop would build new ones at every step.
    vs, bs, ds = list(v), list(b), list(divisor)
    dot, mul = np.dot, np.multiply
    stepwise = None  # logs of the step-by-step renormalisations of redone blocks
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        start, last = 0, n_steps - 1
        while start < last:
            stop = min(start + every, last)
            for prev, cur, bt in zip(vs[start:stop], vs[start + 1:stop + 1], bs[start + 1:stop + 1]):
                dot(prev, trans, out=cur)
                mul(cur, bt, out=cur)
            cur, total = vs[stop], ds[stop]
            dot(cur, sums, out=total)
            if total.min() < _LOW and np.any((total < _LOW) & (vs[start].reshape(shape).sum(-1) > 0)):
                stepwise = np.zeros(divisor.shape) if stepwise is None else stepwise
                for t in range(start + 1, stop + 1):
                    dot(vs[t - 1], trans, out=vs[t])
                    mul(vs[t], bs[t], out=vs[t])
                    stepwise[t] = _renormalise(vs[t].reshape(shape))
                stepwise[stop] -= np.log(SCALE)
                total[...] = 1.0
                cur *= SCALE
            else:
                # A zero row stays zero (divided by `tiny`, not by 0).
                np.maximum(total, tiny, out=total)
                mul(cur.reshape(shape), 1.0 / total[..., None], out=cur.reshape(shape))
                np.putmask(cur, cur < FLUSH * SCALE, 0.0)
            start = stop
        log_scale = np.log(divisor)
    if stepwise is not None:
        log_scale += stepwise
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
    b = np.empty((len(log_b) + 1, log_b.shape[1]))
    np.subtract(log_b, offset[:, None], out=b[:-1])
    np.exp(b[:-1], out=b[:-1])
    b[-1] = 1.0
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
    return kept + left + np.add.reduceat(offset, batch.starts)


def forward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch
            ) -> tuple[np.ndarray, np.ndarray]:
    """Forward variables ``(L, M, K)`` (each step's row summing to one) and the log-likelihood
    of every sequence ``(M,)`` for emission log-densities ``log_b (N, K)`` of ``batch``."""
    b, offset = _scaled_emissions(log_b)
    bt = b[batch.index]
    alpha, log_scale = _recurse(priors * bt[0], _flushed(trans), bt)
    log_lik = _log_likelihood(alpha, log_scale[..., 0], offset, batch)
    with np.errstate(invalid="ignore"):
        alpha /= (alpha @ np.ones(alpha.shape[-1]))[..., None]
    return alpha, log_lik


def forward_backward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch) -> Posteriors:
    """Posteriors for emission log-densities ``log_b (N, K)`` of the sequences in ``batch``."""
    b, offset = _scaled_emissions(log_b)
    n, k = log_b.shape
    # Backward, on every sequence reversed (all start at their last sample), for
    # u_t = beta_t * b_t: u_t = (u_{t+1} A^T) * b_t has the forward form with A^T, so both
    # passes run side by side as one recursion with the block-diagonal matrix diag(A, A^T).
    bt = b[batch.both].reshape(len(batch.index), len(batch.lengths), 2 * k)
    v0 = bt[0].copy()
    v0[:, :k] *= priors
    flushed = _flushed(trans)
    block = np.zeros((2 * k, 2 * k))
    block[:k, :k], block[k:, k:] = flushed, flushed.T
    v, log_scale = _recurse(v0, block, bt, groups=2)
    # Every sample's alpha and u, gathered straight into sample order.
    alpha, u = v.reshape(-1, k)[batch.rows]

    tiny = np.finfo(float).tiny
    # gamma_t ~ predicted_t * b_t * beta_t = predicted_t * u_t, and
    # xi_t(i, j) ~ alpha_{t-1}(i) a_ij b_t(j) beta_t(j) = alpha_{t-1}(i) a_ij u_t(j),
    # both normalised by the same sum at every t (the renormalisations cancel). In sample
    # order the previous step of a sample is the row before it, except at a sequence's start.
    # alpha and u sum to about SCALE: predicted takes it out through the matrix.
    predicted = np.empty_like(alpha)
    np.dot(alpha[:-1], flushed * (1.0 / SCALE), out=predicted[1:])
    predicted[batch.starts] = priors
    gamma = predicted * u
    scale = 1.0 / np.maximum(gamma @ np.ones(k), tiny)
    gamma *= scale[:, None]
    # Entries negligible against their row would make the M-step's matmuls crawl on
    # subnormal numbers.
    np.putmask(gamma, gamma < FLUSH, 0.0)
    u *= scale[:, None]
    u[batch.starts] = 0.0
    xi_sum = trans * (alpha[:-1].T @ u[1:]) * (1.0 / SCALE)
    log_lik = _log_likelihood(v[..., :k], log_scale[..., 0], offset, batch)
    return Posteriors(gamma, xi_sum, gamma[batch.starts], gamma[batch.starts + batch.lengths - 1], log_lik)
