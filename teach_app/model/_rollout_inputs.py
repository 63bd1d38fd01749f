"""The inputs of :meth:`teach_app.model.Reproducer.rollout`, checked before any step: start
points, number of steps, start velocity and pushes. Each error says what to pass instead."""

from __future__ import annotations

import operator
from collections.abc import Mapping

import numpy as np


def rollout_inputs(x0, n_steps, dx0, perturb: Mapping[int, np.ndarray] | None, p: int
                   ) -> tuple[np.ndarray, np.ndarray, int, dict[int, np.ndarray]]:
    """Start points ``x (B, P)`` (a copy; one ``(P,)`` start is ``B = 1``), start velocities
    ``dx (B, P)``, the number of steps and the pushes ``{step: (P,) or (B, P)}`` of a rollout
    from ``x0 (P,)`` or ``(B, P)`` for a model with ``P = p`` position dimensions."""
    x0 = np.asarray(x0, dtype=np.float64)
    x = np.atleast_2d(x0).copy()
    if x0.ndim > 2 or x.shape[1] != p:
        raise ValueError(f"start points have shape {x0.shape}, {x.shape[-1]} coordinates; pass (P,) or (B, P) "
                         f"with the model's P = {p}")
    if not np.all(np.isfinite(x)):
        raise ValueError("start point contains NaN or inf")
    n_steps = _step_count(n_steps)
    dx = np.zeros_like(x) if dx0 is None else _start_velocity(dx0, x0.shape, x.shape)
    return x, dx, n_steps, _pushes(perturb, n_steps, x.shape)


def _step_count(n_steps) -> int:
    """``n_steps`` as an int >= 0, else a ValueError saying so."""
    try:
        n = operator.index(n_steps)
    except TypeError:
        n = -1
    if n < 0:
        raise ValueError(f"n_steps must be an integer >= 0 (the number of control steps), got {n_steps!r}")
    return n


def _start_velocity(dx0, start_shape: tuple[int, ...], shape: tuple[int, ...]) -> np.ndarray:
    """``dx0`` as a finite ``shape`` array; it may be one ``(P,)`` velocity for every start."""
    dx = np.asarray(dx0, dtype=np.float64)
    if dx.shape not in (start_shape, shape[1:]):
        raise ValueError(f"dx0 has shape {dx.shape}; pass the start point's shape {start_shape} "
                         f"(or one velocity {shape[1:]} for every start)")
    if not np.all(np.isfinite(dx)):
        raise ValueError("dx0 contains NaN or inf; pass a finite start velocity")
    return np.broadcast_to(dx, shape).copy()


def _pushes(perturb: Mapping[int, np.ndarray] | None, n_steps: int, shape: tuple[int, int]) -> dict[int, np.ndarray]:
    """``perturb`` checked: integer steps in 0..n_steps, finite ``(P,)`` or ``(B, P)`` displacements."""
    out = {}
    for key, value in (perturb or {}).items():
        try:
            step = operator.index(key)
        except TypeError:
            step = -1
        if not 0 <= step <= n_steps:
            raise ValueError(f"perturb key {key!r} is not a step of this rollout; pass integers in 0..{n_steps}")
        v = np.asarray(value, dtype=np.float64)
        if v.shape not in (shape[1:], shape):
            raise ValueError(f"perturb[{key!r}] has shape {v.shape}; pass a displacement of shape {shape[1:]} "
                             f"(the same for every start) or {shape} (one per start)")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"perturb[{key!r}] contains NaN or inf; pass a finite displacement")
        out[step] = v
    return out
