"""The rollout of one start point with the default controller, arranged for a minimum of numpy calls.

A control step on one start point is a few dozen small vector operations, so its cost is the
per-call overhead of numpy (~0.5 us each), not arithmetic. This loop computes exactly what
:meth:`Reproducer.rollout` computes for one start point with the extended controller, the
"mean" position target and ``kv = 1/dt`` (the defaults), in about a dozen calls per step:

- one matmul gives, for every state, the whitened position ``z_k = L_k^T (x - mu_k)`` (whose
  squared norm is the position log-density), the state's velocity estimate ``E[dx | x]``, its
  centre and a constant 1, from ``[x, 1]``;
- one matmul sums the weighted squared norms per state, with the log-normaliser;
- one matmul of the unnormalised weights gives ``[sum h, sum h E[dx|x], sum h mu]``, so the
  weights' sum comes with the weighted sums;
- the controller's update of ``(dx, x)`` is linear in ``[vel, pos, x]`` with scalar
  coefficients worked out in Python floats, so one (2, 3) @ (3, P) matmul applies it.

Nothing here is factorised or inverted: :func:`lean_layout` rearranges the precomputed bank.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: Outside this range the weighted log-densities are shifted by their maximum before ``exp``
#: (far start points); inside, the shift would cancel in the normalisation, and the weights'
#: sum stays within [e^-5 * floor, e^20], whose reciprocal is finite.
_EXP_LOW, _EXP_HIGH = -5.0, 20.0
#: Beyond this the weighted sums are normalised before the controller's products of them.
_SUM_RANGE = 1e100


@dataclass
class LeanLayout:
    """A state bank rearranged for :func:`rollout_one`.

    ``w (P+1, K P + 1 + K (2P + 1))`` maps ``[x, 1]`` to the whitened positions, a constant 1
    and, per state, ``[1, E[dx | x] (P), mu^x (P)]``; ``s (K P + 1, K)`` sums the squared
    whitened coordinates per state times ``-beta/2`` and adds ``beta log|...|`` (the
    normaliser) through the constant; ``trans (K, K)`` is the transition matrix plus the
    prediction floor (the forward variable's rows are rescaled, never normalised, and
    ``h A + f sum(h) = (h (A + f))``).
    """

    w: np.ndarray
    s: np.ndarray
    priors: np.ndarray
    trans: np.ndarray
    n_states: int
    n_pos: int
    beta: float
    l_max: float
    inv_range: float


def lean_layout(bank, floor: float) -> LeanLayout:
    """Rearrange a control bank (``control._StateBank``) for :func:`rollout_one`."""
    k, p = bank.mu_x.shape
    w_x = bank.w_x.reshape(p, k, 2, p)
    c_x = bank.c_x.reshape(k, 2, p)
    zp = k * p
    w = np.zeros((p + 1, zp + 1 + k * (2 * p + 1)))
    w[:p, :zp] = w_x[:, :, 0].reshape(p, zp)
    w[p, :zp] = c_x[:, 0].reshape(zp)
    w[p, zp] = 1.0
    tail = np.zeros((p + 1, k, 2 * p + 1))
    tail[p, :, 0] = 1.0
    tail[:p, :, 1:p + 1] = w_x[:, :, 1]
    tail[p, :, 1:p + 1] = c_x[:, 1]
    tail[p, :, p + 1:] = bank.mu_x
    w[:, zp + 1:] = tail.reshape(p + 1, -1)
    beta = bank.emission_weight
    s = np.zeros((zp + 1, k))
    s[np.arange(zp), np.repeat(np.arange(k), p)] = -0.5 * beta
    s[zp] = beta * bank.log_norm
    return LeanLayout(w=w, s=s, priors=bank.priors + floor, trans=bank.trans + floor, n_states=k, n_pos=p,
                      beta=beta, l_max=bank.l_max, inv_range=bank.inv_range)


def rollout_one(lay: LeanLayout, x0: np.ndarray, dx0: np.ndarray, n_steps: int, *, dt: float, kp_max: float,
                speed_ref: float | None, perturb: Mapping[int, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``x (n+1, P)``, ``dx (n+1, P)``, ``h (n+1, K)`` (normalised) and ``kp (n+1,)`` of one
    reproduction with the extended controller, mean target and ``kv = 1/dt``.

    ``speed_ref`` is the forward pull's reference speed (None: no forward pull).
    """
    k, p = lay.n_states, lay.n_pos
    zp = k * p + 1
    # buf = [sum h | sum h vel (P) | sum h pos (P) | x (P) | 1]: [x, 1] feeds the first matmul,
    # [vel, pos, x] the controller's, and the weighted sum lands in front of x.
    buf = np.empty(3 * p + 2)
    buf[2 * p + 1:3 * p + 1] = x0
    buf[-1] = 1.0
    xa, vpx, x_now = buf[2 * p + 1:], buf[1:3 * p + 1].reshape(3, p), buf[2 * p + 1:3 * p + 1]
    head, vel = buf[:2 * p + 1], buf[1:p + 1]
    state = np.empty((n_steps + 1, 2, p))    # [dx, x] per step
    state[0, 0], state[0, 1] = dx0, x0
    hs = np.empty((n_steps + 1, k))
    kps = [0.0] * (n_steps + 1)
    coef = np.empty((2, 3))
    w, s_mat, trans, beta = lay.w, lay.s, lay.trans, lay.beta
    l_max, inv_range = lay.l_max, lay.inv_range
    ref2 = None if speed_ref is None else speed_ref * speed_ref
    # Every intermediate has its buffer, every view of one is taken once, and np.dot(out=)
    # is used for its lower overhead than matmul's on vectors this small.
    s = np.empty(w.shape[1])
    z, tail = s[:zp], s[zp:].reshape(k, 2 * p + 1)
    z2, log_n = np.empty(zp), np.empty(k)
    hs[0] = lay.priors
    for t in range(n_steps + 1):
        if t in perturb:
            x_now += perturb[t]
            state[t, 1] = x_now
        np.dot(xa, w, out=s)
        np.multiply(z, z, out=z2)
        np.dot(z2, s_mat, out=log_n)
        top = max(log_n.tolist())
        if not _EXP_LOW < top < _EXP_HIGH:
            log_n -= top
        h = hs[t]
        if t:
            np.dot(hs[t - 1], trans, out=h)
        h *= np.exp(log_n, out=log_n)
        np.dot(h, tail, out=head)
        total = float(buf[0])
        fraction = min(max((l_max - top / beta) * inv_range, 0.0), 1.0)
        kp = kp_max * fraction
        kps[t] = kp
        h *= 1.0 / total
        if not 1.0 / _SUM_RANGE < total < _SUM_RANGE:
            head *= 1.0 / total
            total = 1.0
        if t == n_steps:
            break
        g = dt * kp
        # Coefficients on [sum h vel, sum h pos, x]; the pull's part against vel is removed.
        pull = 0.0
        if ref2 is not None:
            vv, vp, vx = np.dot(vpx, vel).tolist()
            along = (vp / total - vx) / total
            if along < 0.0:
                pull = along / (vv / (total * total) + ref2)
        a = (1.0 - g * pull) / total
        coef[0, 0], coef[0, 1], coef[0, 2] = a, g / total, -g
        coef[1, 0], coef[1, 1], coef[1, 2] = dt * a, dt * g / total, 1.0 - dt * g
        out = state[t + 1]
        np.dot(coef, vpx, out=out)
        np.copyto(x_now, out[1])
    return state[:, 1], state[:, 0], hs, np.array(kps)
