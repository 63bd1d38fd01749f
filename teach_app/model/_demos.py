"""Demonstrations packed once for Baum-Welch: checked, centred, with their quadratic features.

With ``x0 = x - centre`` and the ``D(D+1)/2`` products ``x0_a x0_b`` (a <= b) kept per sample,
both the E-step's Mahalanobis distances and the M-step's second moments become BLAS matmuls
over all samples and states (one per block of :data:`SMALL_PRODUCT` multiply-adds), instead
of a pass per state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage

from teach_app.model._forward_backward import Batch
from teach_app.model._numerics import SMALL_PRODUCT
from teach_app.model.gaussian import LOG_2PI

#: Demonstrations form separate groups (motion alternatives) when the last merge of their
#: clustering is this many times higher than the one before it (on person-like drags, single
#: motions reached up to 4.7 and two variants no less than 7.1: docs/benchmarks.md).
GROUP_GAP = 6.0


def check_demos(demos: Sequence[np.ndarray], n_features: int | None = None) -> list[np.ndarray]:
    """Demonstrations as float64 ``(T_m, D)`` arrays; a ``ValueError`` says what is wrong."""
    if isinstance(demos, np.ndarray) and demos.ndim == 2:
        demos = [demos]
    out = [np.asarray(d, dtype=np.float64) for d in demos]
    if not out:
        raise ValueError("no demonstrations given: pass a list of (T, D) arrays")
    for i, d in enumerate(out):
        if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
            raise ValueError(f"demonstration {i} has shape {d.shape}; expected (T, D) with T >= 1")
        # One sum settles it almost always (it is only inf or NaN if a value is, or it overflows).
        if not np.isfinite(d.sum()) and not np.all(np.isfinite(d)):
            raise ValueError(f"demonstration {i} contains NaN or inf: remove or interpolate those samples")
    dims = {d.shape[1] for d in out}
    if len(dims) != 1:
        raise ValueError(f"demonstrations have different dimensions {sorted(dims)}; all must share D")
    if n_features is not None and out[0].shape[1] != n_features:
        raise ValueError(f"demonstrations have D = {out[0].shape[1]} but the model has D = {n_features}")
    return out


def variances(x: np.ndarray) -> np.ndarray:
    """Per-dimension variance of the data ``(D,)``, a constant coordinate floored relative to the
    others so that regularisation never leaves a zero on the diagonal."""
    # As matrix-vector products: numpy's reductions over a long first axis are slow.
    weights = np.full(len(x), 1.0 / len(x))
    centred = x - weights @ x
    return floor_variances(weights @ (centred * centred))


def floor_variances(var: np.ndarray) -> np.ndarray:
    """:func:`variances` from the plain per-dimension variances ``var (D,)``."""
    top = var.max()
    if top <= 0:
        raise ValueError("every coordinate of the demonstrations is constant: nothing to learn")
    return np.maximum(var, 1e-9 * top)


def motion_groups(demos: Sequence[np.ndarray], max_groups: int) -> np.ndarray:
    """Group label ``(M,)`` of every demonstration: demonstrations of different motion
    alternatives (different shapes, e.g. from different start regions) fall in different groups.

    Each demonstration's path (the positions: the first half of its ``[x, dx]`` columns) is
    resampled to 16 points evenly spaced along its length, in one common scale for every
    axis; Ward clustering is cut where the merge height jumps by more than :data:`GROUP_GAP`.
    One motion gives a single group. Along the path, not in time: a person's pauses and speed
    changes do not make two groups of one motion; in one scale, not per axis: an axis along
    which the motion hardly moves does not magnify the hand's small variations.
    """
    if len(demos) < 2 or max_groups < 2:
        return np.zeros(len(demos), dtype=int)
    p = max(demos[0].shape[1] // 2, 1)
    scale = np.sqrt(variances(np.concatenate(demos))[:p].sum())
    feats = np.stack([_along_path(d[:, :p] / scale, 16).ravel() for d in demos])
    tree = linkage(feats, method="ward")
    heights = tree[:, 2]
    # Cutting off the last g - 1 merges leaves g groups; that cut is worth it when the merge
    # it removes is much higher than the one below it.
    candidates = range(2, min(max_groups, len(demos) - 1) + 1)
    jumps = {g: heights[-(g - 1)] / max(heights[-g], 1e-12) for g in candidates}
    best = max(jumps, key=jumps.get, default=None)
    if best is None or jumps[best] <= GROUP_GAP:
        return np.zeros(len(demos), dtype=int)
    return fcluster(tree, best, criterion="maxclust") - 1


def _along_path(x: np.ndarray, n: int) -> np.ndarray:
    """``(n, P)`` points of the path ``x (T, P)`` evenly spaced along its length (in time if it
    does not move)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))])
    if s[-1] <= 0:
        s = np.linspace(0.0, 1.0, len(x))
    keep = np.append(np.diff(s) > 0, True)  # np.interp needs increasing abscissae
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s[keep], c[keep]) for c in x.T], axis=1)


def kbins_labels(demos: Sequence[np.ndarray], k: int) -> np.ndarray:
    """k-bins state labels of all samples: each group of demonstrations (see
    :func:`motion_groups`) gets its own chain of states, and every demonstration is cut into
    equal time segments along its group's chain. One motion gives the classic k-bins."""
    groups = motion_groups(demos, max_groups=k)
    n_groups = groups.max() + 1
    # States shared out between the groups in proportion to their samples, at least one each.
    sizes = np.array([sum(len(d) for d, g in zip(demos, groups) if g == i) for i in range(n_groups)], float)
    per_group = np.maximum(1, np.floor(k * sizes / sizes.sum()).astype(int))
    while per_group.sum() > k:
        per_group[np.argmax(per_group)] -= 1
    while per_group.sum() < k:
        per_group[np.argmax(sizes / per_group)] += 1
    offsets = np.concatenate([[0], np.cumsum(per_group)[:-1]])
    return np.concatenate([offsets[g] + np.minimum((np.arange(len(d)) * per_group[g]) // len(d), per_group[g] - 1)
                           for d, g in zip(demos, groups)])


@dataclass
class DemoSet:
    """``x (N, D)`` all samples in order, ``centre (D,)`` their mean, ``var (D,)`` their
    variance per dimension (not floored: :func:`floor_variances`), and the sequences' ``batch``.

    ``feature_rows (D(D+1)/2 + D + 1, N)`` holds, for ``x0 = x - centre``, the products
    ``x0_a x0_b`` for ``a <= b`` (row-major upper triangle), then ``x0`` and a row of ones:
    a density is then a matmul with per-state weights, and all the M-step's moments (weights,
    first and second) a matmul with the responsibilities (each in blocks of samples, see
    :meth:`blocks`). Feature-major and contiguous: built and multiplied fastest that way.
    """

    x: np.ndarray
    centre: np.ndarray
    var: np.ndarray
    batch: Batch
    feature_rows: np.ndarray
    _blocks: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    @classmethod
    def pack(cls, demos: Sequence[np.ndarray], n_features: int | None = None) -> DemoSet:
        demos = check_demos(demos, n_features)
        x = np.concatenate(demos)
        n, d = x.shape
        centre = np.full(n, 1.0 / n) @ x  # a matvec: numpy's mean over a long axis 0 is slow
        triangle = _triangle(d)
        n_quad = triangle.size
        # Built feature by feature in (F, N) rows, contiguous: numpy is slow on short rows.
        rows = np.empty((n_quad + d + 1, n))
        x0 = np.subtract(x.T, centre[:, None], out=rows[n_quad:n_quad + d])
        start = 0
        for a in range(d):
            np.multiply(x0[a], x0[a:], out=rows[start:start + d - a])
            start += d - a
        rows[-1] = 1.0
        var = rows[triangle.diagonal] @ np.full(n, 1.0 / n)  # the products x0_a x0_a
        return cls(x, centre, var, Batch.from_lengths(np.array([len(d) for d in demos])), rows)

    @property
    def n_samples(self) -> int:
        return len(self.x)

    def split(self, rows: np.ndarray) -> list[np.ndarray]:
        """Rows in sample order -> one array per demonstration."""
        return np.split(rows, self.batch.starts[1:])

    def blocks(self, n_states: int) -> list[slice]:
        """Blocks of samples for the features' products with ``n_states`` columns or rows
        (see :data:`SMALL_PRODUCT`)."""
        if n_states not in self._blocks:
            size = max(1, SMALL_PRODUCT // (n_states * len(self.feature_rows)))
            self._blocks[n_states] = [slice(a, a + size) for a in range(0, self.n_samples, size)]
        return self._blocks[n_states]

    def log_density(self, means: np.ndarray, prec: np.ndarray, log_det: np.ndarray) -> np.ndarray:
        """``log N(x_n; mu_k, Sigma_k)`` ``(N, K)`` from precision factors ``prec (K, D, D)``
        (``prec prec^T = Sigma^-1``) and their log-determinants ``(K,)``.

        Computed state-major: the result is the transpose of a contiguous ``(K, N)`` array."""
        k, d = means.shape
        triangle = _triangle(d)
        n_quad = triangle.size
        precision = prec @ np.swapaxes(prec, 1, 2)
        m0 = means - self.centre
        pm = (precision @ m0[:, :, None])[:, :, 0]
        top = log_det - 0.5 * d * LOG_2PI
        # -maha / 2 + top = x0' P x0 (-1/2) + x0' P m0 - m0' P m0 / 2 + top; in x0' P x0 over
        # the upper triangle the off-diagonal products count twice.
        weights = np.empty((k, n_quad + d + 1))
        np.multiply(precision.reshape(k, d * d)[:, triangle.flat], triangle.weights, out=weights[:, :n_quad])
        weights[:, n_quad:n_quad + d] = pm
        weights[:, -1] = top - 0.5 * ((pm * m0) @ np.ones(d))
        log_b = np.empty((k, self.n_samples))
        for block in self.blocks(k):
            np.matmul(weights, self.feature_rows[:, block], out=log_b[:, block])
        # A Mahalanobis distance rounded below zero: the density is at most its peak.
        return np.minimum(log_b, top[:, None], out=log_b).T

    def moments(self, gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Weights ``(K,)``, means ``(K, D)`` and covariances ``(K, D, D)`` of the samples under
        responsibilities ``gamma (N, K)``; a state with no weight gets weight 0, the mean
        ``centre`` and a zero covariance."""
        k, d = gamma.shape[1], self.x.shape[1]
        blocks = self.blocks(k)
        parts = np.empty((len(blocks), len(self.feature_rows), k))
        for part, block in zip(parts, blocks):
            np.matmul(self.feature_rows[:, block], gamma[block], out=part)
        sums = (parts[0] if len(blocks) == 1 else parts.sum(0)).T
        triangle = _triangle(d)
        weight = sums[:, -1].copy()  # (a view would be divided by itself below)
        sums /= np.where(weight > 0, weight, 1.0)[:, None]
        m0 = sums[:, triangle.size:triangle.size + d]
        second = sums[:, triangle.symmetric].reshape(k, d, d)
        second -= m0[:, :, None] * m0[:, None, :]
        return weight, m0 + self.centre, second


@dataclass(frozen=True)
class _Triangle:
    """Indices of the row-major upper triangle ``(a, b), a <= b`` of a ``D x D`` matrix:
    ``size = D(D+1)/2``; ``diagonal`` its positions with ``a == b``; ``flat`` its positions in
    the flattened matrix; ``weights`` -1/2 on the diagonal and -1 off it (``-x' P x / 2``
    from the upper triangle of ``P``); ``symmetric (D D,)`` for every ``(a, b)`` of the matrix
    the position of ``(min, max)`` in the triangle."""

    size: int
    diagonal: np.ndarray
    flat: np.ndarray
    weights: np.ndarray
    symmetric: np.ndarray


@cache
def _triangle(d: int) -> _Triangle:
    a, b = np.triu_indices(d)
    lo, hi = np.minimum.outer(np.arange(d), np.arange(d)), np.maximum.outer(np.arange(d), np.arange(d))
    triangle = _Triangle(len(a), np.flatnonzero(a == b), a * d + b, np.where(a == b, -0.5, -1.0),
                         (lo * (2 * d - lo + 1) // 2 + hi - lo).ravel())
    for array in (triangle.diagonal, triangle.flat, triangle.weights, triangle.symmetric):
        array.flags.writeable = False
    return triangle
