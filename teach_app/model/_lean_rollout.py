"""The rollout of one start point with the default controller, arranged for a minimum of numpy calls.

A control step on one start point is a few dozen small vector operations, so its cost is the
per-call overhead of numpy (~0.5 us each), not arithmetic. This loop computes what
:meth:`Reproducer.rollout` computes for one start point with the extended controller, the
"mean" position target and ``kv = 1/dt`` (the defaults; with or without the start offset) in
about a dozen calls per step:

- one matmul of ``[x, delta, 1, s]`` (position, start offset, constant, offset share) gives, for
  every state, the whitened position ``z_k = L_k^T (x - s delta - mu_k)`` (whose squared norm is
  the position log-density), the state's velocity estimate ``E[dx | x - s delta]``, its centre,
  its distance to the goal, and ``(x - s delta) . delta``. The ``delta`` rows of that matrix
  are always zero (the offset enters through the ``s`` row and the ``target . delta`` column):
  they exist only because the matmul's input ``[x, delta, 1, s]`` is a view of the step's one
  buffer, in which ``delta`` sits between ``x`` and the constant for the controller's update;
- one matmul sums the weighted squared norms per state, with the log-normaliser;
- one matmul of the (unnormalised) forward variable gives its sum and the weighted sums of
  everything per state, so normalising is a division of Python floats;
- the controller's update of ``(dx, x)`` is linear in ``[V, P, x, delta]`` (the weighted sums
  of the velocities and centres, the position, the offset) with scalar coefficients worked
  out in Python floats, so one (2, 4) @ (4, P) matmul applies it.

Nothing here is factorised or inverted: :func:`lean_layout` rearranges the precomputed bank.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from teach_app.model import _numerics

#: Outside this range the weighted log-densities are shifted by their maximum before ``exp``
#: (far start points); inside, the shift would cancel in the normalisation.
_EXP_LOW, _EXP_HIGH = -5.0, 20.0
#: The forward variable is rescaled when its sum leaves this range (not at every step: the
#: scale cancels in every ratio, and within it the prediction floor stays a normal float).
_SUM_RANGE = 1e6


@dataclass
class LeanLayout:
    """A state bank rearranged for :func:`rollout_one`; columns of ``w (2P + 2, C)``:

    ``[z_1 .. z_K (K P) | 1 | (x - s delta) . delta | per state: to_goal, 1, target . delta,
    E[dx | x] (P), target (P)]`` (``target`` the state's position target, ``bank.target_x``), rows ``[x (P), delta (P), 1, s]``; the rows and columns that
    depend on the start offset ``delta`` are filled per rollout by :func:`_with_offset`. The
    ``delta`` rows ``p .. 2p`` are always zero: they exist only because the input
    ``[x, delta, 1, s]`` is a view of :func:`rollout_one`'s buffer, where ``delta`` lies between
    ``x`` and the constant (the controller's update reads ``[V, P, x, delta]`` from it).
    ``s (K P + 1, K)`` sums the squared whitened coordinates per state times ``-beta/2`` and adds
    ``beta log|...|`` (the normaliser) through the constant; ``priors``, ``trans (K, K)`` carry the
    bank's prediction floor (``h (A + f) = h A + f sum(h)``: relative to the forward variable's
    sum, as in the batched step).
    """

    w: np.ndarray
    s: np.ndarray
    priors: np.ndarray
    trans: np.ndarray
    target_x: np.ndarray
    n_states: int
    n_pos: int
    beta: float
    l_top: float  # the gain is 0 above this log-density (bank.l_top)
    inv_range: float

    @property
    def _zp(self) -> int:
        return self.n_states * self.n_pos + 1


def lean_layout(bank, to_goal: np.ndarray | None = None) -> LeanLayout:
    """Rearrange a control bank (``control._StateBank``) for :func:`rollout_one`;
    ``to_goal (K,)`` is each state's distance to its goal (start offset), else zeros."""
    k, p = bank.mu_x.shape
    w_x = bank.w_x.reshape(p, k, 2, p)
    c_x = bank.c_x.reshape(k, 2, p)
    zp = k * p + 1
    one = 2 * p
    w = np.zeros((2 * p + 2, zp + 1 + k * (2 * p + 3)))
    w[:p, :zp - 1] = w_x[:, :, 0].reshape(p, zp - 1)
    w[one, :zp - 1] = c_x[:, 0].reshape(zp - 1)
    w[one, zp - 1] = 1.0
    tail = np.zeros((2 * p + 2, k, 2 * p + 3))
    tail[one, :, 0] = 0.0 if to_goal is None else to_goal
    tail[one, :, 1] = 1.0
    tail[:p, :, 3:p + 3] = w_x[:, :, 1]
    tail[one, :, 3:p + 3] = c_x[:, 1]
    tail[one, :, p + 3:] = bank.target_x  # the position target
    w[:, zp + 1:] = tail.reshape(2 * p + 2, -1)
    beta = bank.emission_weight
    s = np.zeros((zp, k))
    s[np.arange(zp - 1), np.repeat(np.arange(k), p)] = -0.5 * beta
    s[zp - 1] = beta * bank.log_norm
    return LeanLayout(w=w, s=s, priors=bank.priors_floored, trans=bank.trans_floored, target_x=bank.target_x.copy(),
                      n_states=k, n_pos=p, beta=beta, l_top=bank.l_top, inv_range=bank.inv_range)


def _with_offset(lay: LeanLayout, delta: np.ndarray) -> np.ndarray:
    """``w`` for a rollout with start offset ``delta (P,)``."""
    k, p, zp = lay.n_states, lay.n_pos, lay._zp
    w = lay.w.copy()
    w[:p, zp] = delta
    tail = w[:, zp + 1:].reshape(2 * p + 2, k, 2 * p + 3)
    tail[2 * p, :, 2] = lay.target_x @ delta
    # GMR sees x - s delta: the share's row is minus delta through the position rows.
    w[2 * p + 1] = -delta @ w[:p]
    return w


def rollout_one(lay: LeanLayout, x0: np.ndarray, dx0: np.ndarray, n_steps: int, *, dt: float, kp_max: float,
                speed_ref: float | None, perturb: Mapping[int, np.ndarray], delta: np.ndarray | None = None,
                inv_r0: float | None = None, max_drop: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``x (n+1, P)``, ``dx (n+1, P)``, ``h (n+1, K)`` (normalised) and ``kp (n+1,)`` of one
    reproduction with the extended controller, mean target and ``kv = 1/dt``.

    ``speed_ref`` is the forward pull's reference speed (None: no forward pull). With a start
    offset ``delta (P,)`` (``start_offset.StartFrame``), ``inv_r0`` is 1 / the expected distance to
    the goal at the start and ``max_drop`` the most the offset's share may fall per step: the
    three are given together or not at all.
    """
    k, p, zp = lay.n_states, lay.n_pos, lay._zp
    offset = delta is not None
    if offset != (inv_r0 is not None) or offset != (max_drop is not None):
        raise ValueError("delta, inv_r0 and max_drop go together: pass all three (start offset) or none")
    delta = np.zeros(p) if delta is None else np.asarray(delta, dtype=np.float64)
    w = _with_offset(lay, delta) if offset else lay.w
    dd = float(delta @ delta)
    # buf = [sum h to_goal, sum h, P . delta | V (P) | P (P) | x (P) | delta (P) | 1 | s]: the
    # first matmul reads [x, delta, 1, s], the controller's [V, P, x, delta], and the weighted
    # sums land in front of them.
    buf = np.empty(4 * p + 5)
    head, rows = buf[:2 * p + 3], buf[3:4 * p + 3].reshape(4, p)
    xa, x_now, vel = buf[2 * p + 3:], buf[2 * p + 3:3 * p + 3], buf[3:p + 3]
    x_now[:] = x0
    buf[3 * p + 3:4 * p + 3] = delta
    buf[-2], buf[-1] = 1.0, 1.0
    state = np.empty((n_steps + 1, 2, p))    # [dx, x] per step
    state[0, 0], state[0, 1] = dx0, x0
    hs = np.empty((n_steps + 1, k))
    kps = [0.0] * (n_steps + 1)
    coef = np.empty((2, 4))
    s_mat, trans, beta = lay.s, lay.trans, lay.beta
    l_top, inv_range = lay.l_top, lay.inv_range
    ref2 = None if speed_ref is None else speed_ref * speed_ref
    # Every intermediate has its buffer, every view of one is taken once, and np.dot(out=)
    # is used for its lower overhead than matmul's on vectors this small (positional `out`:
    # keyword parsing costs per call too).
    s = np.empty(w.shape[1])
    z, tail = s[:zp], s[zp + 1:].reshape(k, 2 * p + 3)
    z2, log_n = np.empty(zp), np.empty(k)
    share, c1 = 1.0, 0.0
    hs[0] = lay.priors
    dot, copyto, mul, exp = _numerics.dot, _numerics.copyto, np.multiply, np.exp
    for t in range(n_steps + 1):
        if t in perturb:
            x_now += perturb[t]
            state[t, 1] = x_now
        dot(xa, w, s)
        mul(z, z, z2)
        dot(z2, s_mat, log_n)
        top = max(log_n.tolist())
        if not _EXP_LOW < top < _EXP_HIGH:
            log_n -= top
        if t:
            h_prev, h = h, hs[t]
            dot(h_prev, trans, h)
        else:
            h = hs[0]
        h *= exp(log_n, log_n)
        dot(h, tail, head)
        to_go, total, pd = buf[:3].tolist()
        fraction = min(max((l_top - top / beta) * inv_range, 0.0), 1.0)
        kp = kp_max * fraction
        kps[t] = kp
        if not 1.0 / _SUM_RANGE < total < _SUM_RANGE:
            h *= 1.0 / total
        if t == n_steps:
            break
        inv_t = 1.0 / total
        if offset:
            # The share of the offset left follows the distance to the goal still to go, never
            # growing back and falling at most max_drop per step; its change is a velocity.
            xd = float(s[zp]) + share * dd  # x . delta
            new = max(min(share, to_go * inv_t * inv_r0), share - max_drop)
            c1, share = (new - share) / dt, new
            buf[-1] = share
        g = dt * kp
        pull = 0.0
        if ref2 is not None:
            # vel = V/T + c1 delta and err = P/T - x + s delta: their products from V's.
            vv, vp, vx, vd = dot(rows, vel).tolist()
            speed2 = vv * inv_t * inv_t
            along = (vp * inv_t - vx + share * vd) * inv_t
            if offset:
                speed2 += c1 * (2.0 * vd * inv_t + c1 * dd)
                along += c1 * (pd * inv_t - xd + share * dd)
            if along < 0.0:
                pull = along / (speed2 + ref2)
        a = 1.0 - g * pull
        e = a * c1 + g * share if offset else 0.0
        coef[0, 0], coef[0, 1], coef[0, 2], coef[0, 3] = a * inv_t, g * inv_t, -g, e
        coef[1, 0], coef[1, 1], coef[1, 2], coef[1, 3] = dt * a * inv_t, dt * g * inv_t, 1.0 - dt * g, dt * e
        out = state[t + 1]
        dot(coef, rows, out)
        copyto(x_now, out[1])
    hs /= hs.sum(1, keepdims=True)
    return state[:, 1], state[:, 0], hs, np.array(kps)
