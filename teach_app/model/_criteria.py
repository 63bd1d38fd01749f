"""How the criteria of :mod:`teach_app.model.selection` look at demonstrations: their correlation
time, the held-out folds, and the reproduction error of a model from their starts."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from teach_app.model._demos import motion_groups
from teach_app.model.hmm import HMM
from teach_app.model.metrics import dtw_distance, resample

if TYPE_CHECKING:
    from teach_app.model.selection import Prepared

#: Held-out criteria use at most this many folds ...
MAX_FOLDS = 4
#: ... over at most this many demonstrations (evenly chosen per motion alternative): beyond
#: that the choice of K no longer changes, only its cost. The reproduction criterion searches
#: on as many.
MAX_SELECTION_DEMOS = 12
#: Reproduction scores: a reproduction that never comes to rest at the learned end counts as
#: this many extents off; the paths are compared at this many points.
NOT_AT_REST = 1.0
PATH_POINTS = 50


def correlation_time(demos: Sequence[np.ndarray]) -> float:
    """The demonstrations' correlation time in samples, at least 1: the integrated
    autocorrelation ``1 + 2 sum_lag rho(lag)`` (up to the first lag where it turns
    negative) of their sample-to-sample changes, averaged over the dimensions (each
    standardised) and the demonstrations."""
    taus = []
    for d in demos:
        step = np.diff(d, axis=0)
        if len(step) < 4:
            continue
        step = step - step.mean(0)
        var = (step * step).sum(0)
        ok = var > 1e-300
        if not ok.any():
            continue
        step = step[:, ok] / np.sqrt(var[ok])
        n = len(step)
        spectrum = np.fft.rfft(step, 2 * n, axis=0)
        rho = np.fft.irfft(np.abs(spectrum) ** 2, axis=0)[:n].mean(1)
        rho = rho / rho[0]
        negative = np.flatnonzero(rho <= 0)
        stop = negative[0] if len(negative) else n
        taus.append(1.0 + 2.0 * rho[1:stop].sum())
    return max(float(np.median(taus)) if taus else 1.0, 1.0)


def evenly(items: list, n: int) -> list:
    """At most ``n`` of ``items``, evenly spaced (all of them if there are no more)."""
    return items if len(items) <= n else [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


def per_group(demos: list[np.ndarray], n: int) -> list[np.ndarray]:
    """At most ``n`` of ``demos``, evenly spaced within each motion alternative, in order."""
    groups = motion_groups(demos, max_groups=4)
    share = max(n // (groups.max() + 1), 2)
    keep = sorted(i for g in range(groups.max() + 1) for i in evenly(list(np.flatnonzero(groups == g)), share))
    return [demos[i] for i in keep]


def folds(demos: Sequence[np.ndarray]) -> list[tuple[list[np.ndarray], list[np.ndarray]]]:
    """``(train, test)`` demonstration lists of the held-out criteria: at most
    :data:`MAX_SELECTION_DEMOS` demonstrations in at most :data:`MAX_FOLDS` folds, dealt
    round-robin within each motion alternative (:func:`motion_groups`) so that every
    training set holds every alternative that has two demonstrations or more."""
    groups = motion_groups(demos, max_groups=4)
    members = [list(np.flatnonzero(groups == g)) for g in range(groups.max() + 1)]
    cap = max(MAX_SELECTION_DEMOS // len(members), 2)
    members = [evenly(m, cap) for m in members]
    n_folds = min(MAX_FOLDS, max(len(m) for m in members))
    fold_of = {}
    turn = 0
    for m in members:
        for i in m:
            fold_of[i] = turn % n_folds
            turn += 1
    used = sorted(fold_of)
    out = []
    for f in range(n_folds):
        train = [demos[i] for i in used if fold_of[i] != f]
        test = [demos[i] for i in used if fold_of[i] == f]
        if train and test:
            out.append((train, test))
    return out


def reproduction_errors(model: HMM, train: Sequence[np.ndarray], test: Sequence[np.ndarray],
                        prepared: Prepared) -> np.ndarray:
    """``(len(test),)``: how far the reproduction from each ``test`` demonstration's start
    (default controller, until rest, at most 2x the demonstration's length) is from it
    (:func:`_apart`, in units of the ``train`` demonstrations' extent), plus
    :data:`NOT_AT_REST` if it never came to rest at the learned end."""
    from teach_app.model.arrival import reproduce_until_rest
    from teach_app.model.control import Reproducer

    pos = prepared.pos_dims
    rep = Reproducer(model, pos_dims=pos, vel_dims=prepared.vel_dims, dt=prepared.dt)
    starts = np.stack([d[0, pos] for d in test])
    # (Rolled out together, until all have come to rest or the bound.)
    arrivals = reproduce_until_rest(rep, starts, int(2 * max(len(d) for d in test)))
    apart = _apart(_paths([a.rollout.x for a in arrivals]), _paths([d[:, pos] for d in test]), _extent(train, pos))
    return apart + np.where([a.at_rest for a in arrivals], 0.0, NOT_AT_REST)


def neighbour_errors(demos: Sequence[np.ndarray], pos: list[int]) -> np.ndarray:
    """``(M,)``: each demonstration's distance to its nearest other one, in the units of
    :func:`reproduction_errors`: what a reproduction from its start cannot be expected to beat,
    where the demonstrations themselves differ (e.g. the hand's turn at the end). Zeros for a
    single demonstration."""
    if len(demos) < 2:
        return np.zeros(len(demos))
    paths = _paths([d[:, pos] for d in demos])
    i, j = np.triu_indices(len(demos), 1)
    table = np.full((len(demos), len(demos)), np.inf)
    table[i, j] = table[j, i] = _apart(paths[i], paths[j], _extent(demos, pos))
    return table.min(1)


def _extent(demos: Sequence[np.ndarray], pos: list[int]) -> float:
    """The diagonal of the demonstrations' positions' box."""
    return float(np.linalg.norm(np.ptp(np.concatenate([d[:, pos] for d in demos]), axis=0))) + 1e-12


def _paths(trajectories: Sequence[np.ndarray]) -> np.ndarray:
    """``(B, PATH_POINTS, P)``: each trajectory resampled evenly in time."""
    return np.stack([resample(x, PATH_POINTS) for x in trajectories])


def _apart(a: np.ndarray, b: np.ndarray, extent: float) -> np.ndarray:
    """``(B,)``: how far paths ``a`` and ``b`` (:func:`_paths`) are apart, in units of
    ``extent``: the mean distance of their matched points (DTW) plus the distance of their ends."""
    return (dtw_distance(a, b) / PATH_POINTS + np.linalg.norm(a[:, -1] - b[:, -1], axis=1)) / extent
