"""Fidelity measures of a reproduction against a demonstration (docs/method.md section 7).

Trajectories are ``(T, P)`` arrays of positions (or velocities) in the same units; functions
that compare sample by sample need the same ``T``, so resample first with :func:`resample`
(the LASA protocol keeps 100 samples per demonstration, the final one included).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist


def _traj(a: np.ndarray, name: str, min_len: int = 1) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim < 2 or a.shape[-2] < min_len:
        raise ValueError(f"{name} has shape {a.shape}; expected (T, P) with T >= {min_len}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf: a reproduction diverged or data is missing")
    return a


def _same(a: np.ndarray, b: np.ndarray, names: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
    a, b = _traj(a, names[0]), _traj(b, names[1])
    if a.shape[-2:] != b.shape[-2:]:
        raise ValueError(f"{names[0]} {a.shape} and {names[1]} {b.shape} differ in shape: resample both "
                         "to the same number of samples first (metrics.resample)")
    return a, b


def resample(traj: np.ndarray, n: int) -> np.ndarray:
    """``n`` samples ``(..., n, P)`` of ``traj (..., T, P)`` evenly spaced in index (that is, in
    time for a uniformly sampled trajectory), linearly interpolated, first and last kept exactly."""
    traj = _traj(traj, "traj")
    if n < 2:
        raise ValueError(f"n must be at least 2 to keep both ends, got {n}")
    t = traj.shape[-2]
    if t == 1:
        return np.repeat(traj, n, axis=-2)
    pos = np.linspace(0.0, t - 1, n)
    i0 = np.minimum(np.floor(pos).astype(int), t - 2)
    w = (pos - i0)[:, None]
    out = (1.0 - w) * np.take(traj, i0, axis=-2) + w * np.take(traj, i0 + 1, axis=-2)
    out[..., -1, :] = traj[..., -1, :]
    return out


def rmse(a: np.ndarray, b: np.ndarray) -> float | np.ndarray:
    """Root mean squared Euclidean distance between positions ``a`` and ``b`` ``(..., T, P)``
    sample by sample (same units as the data); batched over leading axes."""
    a, b = _same(a, b, ("a", "b"))
    out = np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1), axis=-1))
    return float(out) if out.ndim == 0 else out


def velocity_rmse(model_vel: np.ndarray, demo_vel: np.ndarray) -> float | np.ndarray:
    """:func:`rmse` of the model's velocities at the demonstration's positions against the
    demonstrated velocities, both ``(..., T, P)``."""
    model_vel, demo_vel = _same(model_vel, demo_vel, ("model_vel", "demo_vel"))
    return rmse(model_vel, demo_vel)


def direction_error(model_vel: np.ndarray, demo_vel: np.ndarray) -> float:
    """Mean of ``1 - cos(angle)`` between model and demonstrated velocities ``(T, P)``: 0 when
    they are parallel, 1 when orthogonal, 2 when opposite. Samples where either velocity is
    zero (relative to the largest, e.g. the rest at the end of a LASA demo) have no direction
    and are left out."""
    a, b = _same(model_vel, demo_vel, ("model_vel", "demo_vel"))
    a, b = a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1])
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    keep = (na > 1e-12 * max(na.max(), 1e-300)) & (nb > 1e-12 * max(nb.max(), 1e-300))
    if not keep.any():
        raise ValueError("every sample has a zero velocity: no direction to compare")
    cos = np.einsum("np,np->n", a[keep], b[keep]) / (na[keep] * nb[keep])
    return float(np.mean(1.0 - np.clip(cos, -1.0, 1.0)))


def final_error(repro: np.ndarray, target_end: np.ndarray) -> float | np.ndarray:
    """Euclidean distance from the last sample of ``repro (..., T, P)`` to ``target_end (P,)``
    (e.g. the demonstrations' mean end point)."""
    repro = _traj(repro, "repro")
    target = np.asarray(target_end, dtype=np.float64)
    if target.shape[-1] != repro.shape[-1]:
        raise ValueError(f"target_end has {target.shape[-1]} coordinates, repro has {repro.shape[-1]}")
    out = np.linalg.norm(repro[..., -1, :] - target, axis=-1)
    return float(out) if out.ndim == 0 else out


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float | np.ndarray:
    """Dynamic time warping distance: the sum of Euclidean distances between matched samples
    along the optimal monotone warping path from ``(0, 0)`` to ``(T_a - 1, T_b - 1)`` (steps
    (1, 0), (0, 1), (1, 1)); ``a (..., T_a, P)``, ``b (..., T_b, P)`` with the same leading
    shape, batched over it (a float for ``(T, P)`` inputs).

    Sampling assumption: the value is a *sum* over the path, so it grows with the number of
    samples; it compares timing-free shape only between trajectories sampled alike. Compare
    values computed on the same number of samples per trajectory (the LASA protocol: 100
    evenly spaced samples per demonstration, last included; :func:`resample` for
    reproductions), never a 1000-sample DTW with a 100-sample one.

    Row by row: within a row, ``D[i, j] = min(t_j, c_ij + D[i, j-1])`` with
    ``t_j = c_ij + min(D[i-1, j-1], D[i-1, j])`` unrolls to ``C_j + min_{k<=j}(t_k - C_k)``
    with ``C`` the row's cumulative cost, so each row is a cumulative minimum, not a loop.
    """
    a, b = _traj(a, "a"), _traj(b, "b")
    if a.shape[:-2] != b.shape[:-2] or a.shape[-1] != b.shape[-1]:
        raise ValueError(f"a {a.shape} and b {b.shape} must be (..., T, P) with the same leading shape and the same P")
    if a.ndim == 2:
        cost = cdist(a, b)[None]
    else:
        cost = np.linalg.norm(a[..., :, None, :] - b[..., None, :, :], axis=-1).reshape(-1, a.shape[-2], b.shape[-2])
    row = np.cumsum(cost[:, 0], axis=1)
    for c in np.moveaxis(cost, 1, 0)[1:]:
        t = c.copy()
        t[:, 0] += row[:, 0]
        t[:, 1:] += np.minimum(row[:, :-1], row[:, 1:])
        cum = np.cumsum(c, axis=1)
        row = cum + np.minimum.accumulate(t - cum, axis=1)
    return float(row[0, -1]) if a.ndim == 2 else row[:, -1].reshape(a.shape[:-2])


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _crossing(p: np.ndarray, p2: np.ndarray, q: np.ndarray, q2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whether segments ``p-p2`` and ``q-q2`` (``(N, 2)`` each) cross in their interiors, and where."""
    r, s = p2 - p, q2 - q
    denom = _cross(r, s)
    safe = np.where(denom == 0, 1.0, denom)
    t = _cross(q - p, s) / safe
    u = _cross(q - p, r) / safe
    hit = (denom != 0) & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    return hit, p + t[:, None] * r


def _triangle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return 0.5 * np.abs(_cross(b - a, c - a))


def swept_error_area(a: np.ndarray, b: np.ndarray, n: int | None = None) -> float:
    """Area swept between 2-D trajectories ``a (T_a, 2)`` (reproduction) and ``b (T_b, 2)``
    (demonstration): both are resampled to ``n`` samples (default ``max(T_a, T_b)``), and the
    areas of the quadrilaterals ``a_i, a_i+1, b_i+1, b_i`` are summed (units: squared length).

    Where the two paths cross inside a step (or the rungs ``a_i b_i`` and ``a_i+1 b_i+1`` cross),
    the quadrilateral is a bow-tie: its area is that of its two triangles, not the shoelace
    value (which would cancel them).
    """
    a, b = _traj(a, "a", 2), _traj(b, "b", 2)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != 2 or b.shape[1] != 2:
        raise ValueError(f"swept_error_area is for 2-D paths; got a {a.shape} and b {b.shape}")
    n = max(len(a), len(b)) if n is None else int(n)
    a, b = resample(a, n), resample(b, n)
    a0, a1, b0, b1 = a[:-1], a[1:], b[:-1], b[1:]
    # Shoelace of a0 -> a1 -> b1 -> b0.
    area = 0.5 * np.abs(_cross(a0, a1) + _cross(a1, b1) + _cross(b1, b0) + _cross(b0, a0))
    paths_cross, p = _crossing(a0, a1, b0, b1)
    rungs_cross, q = _crossing(a0, b0, a1, b1)
    area = np.where(paths_cross, _triangle(a0, p, b0) + _triangle(p, a1, b1), area)
    area = np.where(rungs_cross & ~paths_cross, _triangle(a0, a1, q) + _triangle(q, b1, b0), area)
    return float(area.sum())
