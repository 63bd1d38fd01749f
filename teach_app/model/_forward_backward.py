"""Scaled forward-backward for many sequences at once.

All sequences (padded to a common length) and both passes advance together: the backward pass
runs on the reversed sequences in the same form as the forward one, side by side with it, so
every time step is two numpy calls (a 2-D ``dot`` with a block-diagonal matrix and a
multiply) on one ``(M, 2 (K + 1))`` block, whatever the number of demonstrations. The extra
column per pass is a constant that adds a tiny floor to every value at every step, so that
no value ever becomes a subnormal float (those make every later operation on them ~100x
slower). Rows are renormalised every 32 steps rather than every step, keeping the log of
what was divided out (the log-likelihood); a block whose scale fell too low is recomputed
with renormalisation at every step and without the floor, so no sequence length or distance
underflows and the floor never matters. Posteriors are then formed directly in sample order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from teach_app.model._numerics import FLUSH, flush, flushed_exp
from teach_app.model._numerics import dot as dot_undispatched
_TINY = float(np.finfo(float).tiny)


@dataclass
class Batch:
    """Sequences of different lengths packed for batched recursions, time first.

    Built from ``lengths (M,)``; derived: ``starts (M,)`` and ``ends (M,)`` first and last row
    of every sequence in the concatenated samples, ``index (L, M)`` mapping (step, sequence)
    to a row of them (``N``, one past the last row, past a sequence's end), ``valid (L, M)``
    where it holds a sample, ``both (L, M, 2)`` ``index`` side by side with the same map of
    every sequence read backwards from its last sample (one gather fills both passes), and
    ``rows (2, N)`` where every sample's forward and backward values sit in the recursion's
    flattened ``(L, M, 2)``.
    """

    lengths: np.ndarray
    starts: np.ndarray = field(init=False, repr=False)
    ends: np.ndarray = field(init=False, repr=False)
    index: np.ndarray = field(init=False, repr=False)
    valid: np.ndarray = field(init=False, repr=False)
    both: np.ndarray = field(init=False, repr=False)
    rows: np.ndarray = field(init=False, repr=False)
    _workspace: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self) -> None:
        lengths = self.lengths = np.asarray(self.lengths, dtype=np.int64)
        self.starts = np.cumsum(lengths) - lengths
        self.ends = self.starts + lengths - 1
        steps = np.arange(lengths.max())[:, None]
        self.valid = steps < lengths
        end = self.ends[-1] + 1
        self.index = np.where(self.valid, self.starts + steps, end)
        reverse = np.where(self.valid, self.ends - steps, end)
        self.both = np.stack([self.index, reverse], axis=-1)
        # Where every sample's forward and backward values sit in the recursion's (L, M, 2):
        # scattered from the (step, sequence) positions that hold a sample.
        rows = np.empty((2, int(lengths.sum())), dtype=np.int64)
        where = np.arange(self.index.size).reshape(self.index.shape) * 2
        rows[0, self.index[self.valid]] = where[self.valid]
        rows[1, reverse[self.valid]] = where[self.valid] + 1
        self.rows = rows

    def workspace(self, groups: int, width: int) -> tuple[np.ndarray, np.ndarray, list]:
        """For :func:`_recurse`: one step's products ``(M, groups * width)``, the values
        ``(L, M, groups, width)`` and the list of their per-step ``(M, groups * width)`` views,
        made once per batch and shape: Baum-Welch runs the same recursion every iteration, and
        building L views costs as much as ~L/8 steps. What a caller keeps from the values
        must be copied before the next call."""
        key = (groups, width)
        if key not in self._workspace:
            shape = (len(self.index), len(self.lengths), groups, width)
            v = np.empty(shape)
            flat = (len(self.index), len(self.lengths), groups * width)
            self._workspace[key] = (np.empty(flat[1:]), v, list(v.reshape(flat)))
        return self._workspace[key]

    @classmethod
    def from_lengths(cls, lengths: np.ndarray) -> Batch:
        """The batch of sequences of ``lengths (M,)`` (all at least 1)."""
        return cls(lengths)


#: Steps between renormalisations. A block is only recomputed step by step if it lost more
#: than ``_LOW``, about 1e-6 per step on average: rare on real data (none in a whole fit of
#: the benchmark's or the tests' demonstrations), and then only that block pays for it.
RENORMALISE_EVERY = 32
_LOW = 1e-200
#: Rows are renormalised to sum to this rather than to one, so that a forward row (at most
#: this) times a backward row (which can grow by up to K per step, K^32 in a block) stays far
#: from overflow, and a row that is not recomputed stays above ``SCALE * _LOW = 1e-100``.
SCALE = 1e100
#: Added to every value at every step (through a constant column in the recursion's matrix):
#: no value can then decay into a subnormal float, which would make every matmul and multiply
#: touching it ~100x slower. Rows of a block that is not recomputed stay above 1e-100, so the
#: floor is below 1e-98 of any row (the level :data:`FLUSH` already neglects); a recomputed
#: block goes without it, and a row that died is kept at zero.
FLOOR = 1e-200


def _step_matrix(trans: np.ndarray, groups: int) -> np.ndarray:
    """Block-diagonal ``(G (K+1), G (K+1))``: per group ``[[A_g, 0], [FLOOR / SCALE, 1]]``, so
    that the constant last value (``SCALE``) of each group adds :data:`FLOOR` to all the
    others; ``A_0`` is ``trans (K, K)``, ``A_1`` (the backward pass) its transpose."""
    template, at = _step_layout(groups, len(trans))
    step = template.copy()
    step.flat[at] = trans.ravel()
    return step


@cache
def _step_layout(groups: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_step_matrix` without the transitions, and where (flat) ``trans.ravel()`` goes
    in every group ``(G, K K)``."""
    n = groups * (k + 1)
    template = np.zeros((groups, k + 1, groups, k + 1))
    diagonal = np.arange(groups)
    template[diagonal, k, diagonal, :k] = FLOOR / SCALE
    template[diagonal, k, diagonal, k] = 1.0
    i, j = np.divmod(np.arange(k * k), k)  # row and column of every entry of trans.ravel()
    # Group 0 takes A, group 1 (the backward pass) its transpose.
    blocks = [(i, j), (j, i)][:groups]
    at = np.stack([(g * (k + 1) + r) * n + g * (k + 1) + c for g, (r, c) in enumerate(blocks)])
    template.flags.writeable = at.flags.writeable = False
    return template.reshape(n, n), at


def _recurse(v0: np.ndarray, step: np.ndarray, workspace: tuple, emissions: Callable[[int, int], np.ndarray]
             ) -> tuple[np.ndarray, np.ndarray]:
    """``v_t ~ (v_{t-1} @ A_g) * b_t`` for every sequence and every group ``g`` side by side.

    ``v0 (M, G, K)``; ``step``: :func:`_step_matrix` of the groups' ``A_g``; ``workspace``:
    :meth:`Batch.workspace`, whose values buffer holds the emissions ``b (L, M, G, K + 1) >= 0``
    with ``b[..., K] = 1`` (time first; ``b[0]`` unused), overwritten with the values (one
    array fewer to walk through); ``emissions(start, stop)`` gives ``b[start:stop]`` again.
    One step of all groups and sequences is one 2-D ``dot`` with the block-diagonal ``step``
    and one multiply, the fewest numpy calls there can be.
    Returns the values ``v (L, M, G, K + 1)`` (the array ``b``), each row renormalised to sum
    to :data:`SCALE` at the end of every block of :data:`RENORMALISE_EVERY` steps, the last
    column the constant ``SCALE``; and ``log_scale (L, M, G)``: the log of what was divided
    out at each step, so that the unnormalised value at step t is
    ``v_t exp(sum_{s <= t} log_scale_s)``.
    A block whose scale fell below ``_LOW`` where it had not been zero is recomputed
    renormalising at every step (without the floor), so only that block pays for it.
    """
    products, v, vs = workspace
    n_steps, m, groups, k1 = v.shape
    k = k1 - 1
    totals = _group_totals(groups, k)
    v[0, ..., k] = SCALE
    np.multiply(v0, SCALE, out=v[0, ..., :k])
    every = RENORMALISE_EVERY
    stops = [*range(every, n_steps - 1, every), n_steps - 1] if n_steps > 1 else []
    # Per block end, every value's divisor: its group's total / SCALE (1 for the constant).
    divisors = np.empty((len(stops), m, groups * k1))
    dot, mul, least = dot_undispatched, np.multiply, np.minimum.reduce
    stepwise = None  # logs of the step-by-step renormalisations of redone blocks
    start = 0
    for stop, divisor in zip(stops, divisors):
        for prev, cur in zip(vs[start:stop], vs[start + 1:stop + 1]):
            dot(prev, step, products)  # positional `out`: keyword parsing costs per step
            mul(products, cur, cur)  # cur held b_t
        dot(vs[stop], totals, divisor)
        if least(divisor, None) < _LOW:
            by_group = divisor.reshape(m, groups, k1)
            alive = dot(vs[start], totals).reshape(m, groups, k1)[..., 0] > 0
            if np.any((by_group[..., 0] < _LOW) & alive):
                stepwise = _redo(v, start, stop, step, emissions(start + 1, stop + 1), stepwise)
                divisor[...] = 1.0
                start = stop
                continue
            # A row that had died stays dead: only the floor was left in it. Its constant
            # goes too, so that no floor is added to it any more.
            dead = ~alive
            v[start:stop + 1][:, dead] = 0.0
            by_group[dead] = 1.0
        np.divide(vs[stop], divisor, out=vs[stop])
        start = stop
    log_scale = np.zeros((n_steps, m, groups))
    log_scale[0] = -np.log(SCALE)
    log_scale[stops] = np.log(divisors[:, :, ::k1])  # (all positive: dead rows divide by one)
    if stepwise is not None:
        log_scale += stepwise
    return v, log_scale


def _redo(v: np.ndarray, start: int, stop: int, step: np.ndarray, b: np.ndarray,
          stepwise: np.ndarray | None) -> np.ndarray:
    """Recompute steps ``start + 1 .. stop`` of :func:`_recurse` from their emissions ``b``,
    renormalising every step's rows to :data:`SCALE`, without the floor; returns the logs of
    the renormalisations (``(L, M, G)``, accumulated)."""
    k = v.shape[-1] - 1
    stepwise = np.zeros(v.shape[:-1]) if stepwise is None else stepwise
    constant = np.arange(k, len(step), k + 1)
    plain = step.copy()
    plain[constant] = 0.0
    plain[constant, constant] = 1.0
    log_scale = np.log(SCALE)
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        shape = (v.shape[1], -1)
        for t in range(start + 1, stop + 1):
            dot_undispatched(v[t - 1].reshape(shape), plain, v[t].reshape(shape))
            v[t] *= b[t - start - 1]
            # At SCALE like every other row: products formed again from these rows (the
            # posteriors' predicted values) then carry the floor as negligibly as elsewhere.
            stepwise[t] = _renormalise(v[t, ..., :k]) - log_scale
            v[t, ..., :k] *= SCALE
    return stepwise


@cache
def _ones(n: int) -> np.ndarray:
    ones = np.ones(n)
    ones.flags.writeable = False
    return ones


@cache
def _group_totals(groups: int, k: int) -> np.ndarray:
    """``(G (K+1), G (K+1))``: in one dot, every value's group total divided by :data:`SCALE`
    (so that dividing by it brings the group to SCALE), and 1 for the constant (``SCALE``)."""
    g = np.arange(groups)
    totals = np.zeros((groups, k + 1, groups, k + 1))
    totals[g, :k, g, :k] = 1.0 / SCALE
    totals[g, k, g, k] = 1.0 / SCALE
    totals = totals.reshape(groups * (k + 1), groups * (k + 1))
    totals.flags.writeable = False
    return totals


def _renormalise(row: np.ndarray) -> np.ndarray:
    """Divide ``row (..., K)`` by its sums in place; returns their logs."""
    total = row.sum(-1)
    row /= np.where(total > 0, total, 1.0)[..., None]
    # Only what would be a subnormal float one step later: a value far below its row can still
    # take over when later samples favour its state (a left-to-right chain meeting samples of
    # an earlier state), so it is kept as long as it is representable.
    np.putmask(row, row < 1e-290, 0.0)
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
    """``b (N + 1, K + 1)`` with the best state at 1 for every sample, a last row of ones for
    the padding past each sequence's end and a last column of ones (the recursion's constant
    column); the log offsets ``(N,)`` removed to get there."""
    # State-major while it works: numpy is many times slower on a short last axis (the
    # HMM's densities already come state-major).
    by_state = np.ascontiguousarray(log_b.T)
    offset = by_state.max(0)
    scaled = flushed_exp(by_state - offset)
    b = np.empty((len(log_b) + 1, log_b.shape[1] + 1))
    b[:-1, :-1] = scaled.T
    b[:, -1] = 1.0
    b[-1] = 1.0
    return b, offset


def _flushed(trans: np.ndarray) -> np.ndarray:
    return trans * (trans >= FLUSH)


def _log_likelihood(last: np.ndarray, log_scale: np.ndarray, offset: np.ndarray, batch: Batch) -> np.ndarray:
    """Per sequence: what was divided out up to its last step, plus what is left there, plus the
    emissions' offsets. ``last (M, K)`` the forward values at every sequence's last step and
    ``log_scale (L, M)`` of the forward pass."""
    left = last @ _ones(last.shape[-1])
    if left.min() > 0:
        left = np.log(left)
    else:
        with np.errstate(divide="ignore"):
            left = np.log(left)
    return np.where(batch.valid, log_scale, 0.0).sum(0) + left + np.add.reduceat(offset, batch.starts)


def forward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch
            ) -> tuple[np.ndarray, np.ndarray]:
    """Forward variables ``(L, M, K)`` and the log-likelihood of every sequence ``(M,)`` for
    emission log-densities ``log_b (N, K)`` of ``batch``.

    Where ``batch.valid``, each step's row sums to one, except in a sequence of probability
    zero (log-likelihood ``-inf``): its rows are NaN (zero over zero) from where it died on.
    Rows past a sequence's end are padding."""
    b, offset = _scaled_emissions(log_b)
    k = log_b.shape[1]
    work = batch.workspace(1, k + 1)
    index = batch.index[..., None]
    # (mode="clip": the indices are right by construction, and "raise" buffers `out`.)
    bt = np.take(b, index, axis=0, out=work[1], mode="clip")
    v, log_scale = _recurse((priors * bt[0, :, :, :k]), _step_matrix(_flushed(trans), 1), work,
                            lambda start, stop: np.take(b, index[start:stop], axis=0))
    alpha = v[:, :, 0, :k]
    last = alpha[batch.lengths - 1, np.arange(len(batch.lengths))]
    log_lik = _log_likelihood(last, log_scale[..., 0], offset, batch)
    with np.errstate(invalid="ignore"):
        alpha = alpha / (alpha @ np.ones(k))[..., None]
    return alpha, log_lik


def forward_backward(log_b: np.ndarray, priors: np.ndarray, trans: np.ndarray, batch: Batch) -> Posteriors:
    """Posteriors for emission log-densities ``log_b (N, K)`` of the sequences in ``batch``."""
    b, offset = _scaled_emissions(log_b)
    n, k = log_b.shape
    # Backward, on every sequence reversed (all start at their last sample), for
    # u_t = beta_t * b_t: u_t = (u_{t+1} A^T) * b_t has the forward form with A^T, so both
    # passes run side by side as one recursion (groups 0 and 1).
    work = batch.workspace(2, k + 1)
    bt = np.take(b, batch.both, axis=0, out=work[1], mode="clip")
    v0 = bt[0, :, :, :k].copy()
    v0[:, 0] *= priors
    step = _step_matrix(_flushed(trans), 2)
    v, log_scale = _recurse(v0, step, work, lambda start, stop: np.take(b, batch.both[start:stop], axis=0))
    # Straight into sample order: every sample's u_t and alpha_t, and predicted_t = alpha_{t-1} A
    # formed again as the recursion did (with the floor; priors at a sequence's start). The
    # constant column comes along (contiguous rows are much faster to work on) as a state of
    # zero weight.
    u, alpha = np.take(v.reshape(-1, k + 1), batch.rows[::-1], axis=0)
    predicted = b[:n]  # (the emissions are no longer needed: their memory is still in the cache)
    dot_undispatched(alpha[:-1], step[:k + 1, :k + 1], predicted[1:])
    u[:, k] = 0.0
    predicted[batch.starts, :k] = priors

    tiny = _TINY
    # gamma_t ~ predicted_t * b_t * beta_t = predicted_t * u_t, normalised at every t (the
    # renormalisations cancel), and xi_t(i, j) ~ alpha_{t-1}(i) a_ij u_t(j) with the same
    # normaliser: alpha_{t-1}(i) a_ij gamma_t(j) / predicted_t(j). That form keeps every
    # factor between 1e-200 and 1e200 (predicted carries the floor), where u_t / normaliser
    # can overflow or fall into subnormals. In sample order the previous step of a sample is
    # the row before it, except at a sequence's start.
    # (In the gathered arrays' own memory: the working set stays within the cache.)
    gamma = np.multiply(predicted, u, out=u)
    # (+ tiny: a dead row stays zero, and a sum above 1e-200 changes by less than 1e-107.)
    gamma *= (1.0 / (gamma @ _ones(k + 1) + tiny))[:, None]
    # Entries negligible against their row would make the M-step's matmuls crawl on
    # subnormal numbers.
    flush(gamma)
    # Where nothing was predicted (a dead row, a zero prior) gamma is zero too.
    ratio = np.divide(gamma, np.maximum(predicted, tiny, out=predicted), out=predicted)
    ratio[batch.starts] = 0.0
    xi_sum = trans * (alpha[:-1].T @ ratio[1:])[:k, :k]
    gamma = gamma[:, :k]
    log_lik = _log_likelihood(alpha[batch.ends, :k], log_scale[..., 0], offset, batch)
    return Posteriors(gamma, xi_sum, gamma[batch.starts], gamma[batch.ends], log_lik)
