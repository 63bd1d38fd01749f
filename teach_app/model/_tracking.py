"""Minimal-intervention tracking of an HMM's state sequence (a finite-horizon LQR).

The remedy the Calinon lab uses with task-parameterized models (Calinon 2016, section 5):
instead of regressing a velocity from each state (which a product of frame Gaussians can turn
into a divergent local system), the hand follows the sequence of the states' centres, each
held for its expected duration, with a stiffness given by the state's precision: stiff where
the demonstrations agree (a via landmark, the end landmark), compliant where they did not.

The system is the controller's double integrator, ``z = [x, dx]`` with semi-implicit Euler
``dx' = dx + dt u``, ``x' = x + dt dx'``; the cost per step is
``(z - mu_s)^T Lambda_s (z - mu_s) + u^T R u`` with ``mu_s``, ``Lambda_s`` the centre and
precision of the state planned for that step. After the plan the hand rests on the last state
(velocity target zero). The Riccati recursion runs once per model and start state (at
construction or on the first rollout from that state); a control step is ``u = -K_t z + k_t``,
one small matmul.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_discrete_are

from teach_app.model.gaussian import LOG_2PI, precision_cholesky
from teach_app.model.hmm import HMM
from teach_app.model._start_offset import chain_ends

#: Default natural frequency (rad/s) with which a typical state is tracked in its stiffest
#: direction: it sets the control cost ``R = lambda / omega^4`` (``lambda`` the median over the
#: states of their largest position precision), so the choice does not depend on the units of
#: the data. Stiffer states are tracked faster, compliant ones slower (minimal intervention).
BANDWIDTH = 8.0


@dataclass
class Plan:
    """A planned reproduction: ``states (T,)`` the state of every step, and the feedback
    ``gains (T + 1, P, 2P)`` and ``feedforward (T + 1, P)`` (the last entry: at rest on the
    final state, used for every step past the plan)."""

    states: np.ndarray
    gains: np.ndarray
    feedforward: np.ndarray


class StateTracker:
    """LQR tracking of the states of ``model`` (an :class:`HMM` over ``[x, dx]`` in the world).

    ``bandwidth`` (rad/s): see :data:`BANDWIDTH`. ``durations``: the steps each state is held
    (default: its expected duration ``1 / (1 - a_kk)``). ``goal``: ``(mean (D,), cov (D, D))``
    in the model's dimensions, where the hand comes to rest after the plan (a TP-HMM's fused
    goal, :meth:`~teach_app.model.tp_hmm.TPHMM.fuse_goal`); default the centre and precision
    of the state that ends the chain of the likeliest first state.
    """

    def __init__(self, model: HMM, pos_dims, vel_dims, dt: float, *, bandwidth: float = BANDWIDTH,
                 durations: np.ndarray | None = None, goal: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        if not bandwidth > 0:
            raise ValueError(f"bandwidth must be positive (rad/s), got {bandwidth}")
        pos, vel = list(pos_dims), list(vel_dims)
        p = len(pos)
        order = pos + vel
        self.model, self.dt, self.p = model, float(dt), p
        self.mu = model.means[:, order]                                  # (K, 2P)
        cov = model.covs[:, order][:, :, order]
        u, _ = precision_cholesky(cov)
        self.precision = u @ np.swapaxes(u, 1, 2)                         # (K, 2P, 2P)
        self.precision = 0.5 * (self.precision + np.swapaxes(self.precision, 1, 2))
        self._pos_prec, self._pos_logdet = precision_cholesky(cov[:, :p, :p])
        # Each state's stiffest direction; the median state sets the scale (the tightest one,
        # often the goal's neighbour, would make every other state too compliant).
        typical = float(np.median(np.linalg.eigvalsh(self.precision[:, :p, :p])[:, -1]))
        self.r = typical / bandwidth**4 * np.eye(p)
        stay = np.clip(np.diag(model.trans), 0.0, 1.0 - 1e-6)
        self.durations = (np.maximum(1, np.round(1.0 / (1.0 - stay))).astype(int) if durations is None
                          else np.maximum(1, np.asarray(durations, dtype=int)))
        eye, zero = np.eye(p), np.zeros((p, p))
        self.a = np.block([[eye, dt * eye], [zero, eye]])
        self.b = np.vstack([dt * dt * eye, dt * eye])
        finals = getattr(model, "finals", None)
        self._ends = chain_ends(model.trans, finals)
        self._succ = (model.trans - np.diag(np.diag(model.trans))).argmax(1)
        if goal is None:  # rest on the last state's centre
            last = self._ends[int(np.argmax(model.priors))]
            rest_mu, rest_q = self.mu[last].copy(), self.precision[last]
        else:
            goal_mean, goal_cov = (np.asarray(g, dtype=np.float64) for g in goal)
            rest_mu = goal_mean[order]
            g, _ = precision_cholesky(goal_cov[order][:, order][None])
            rest_q = g[0] @ g[0].T
        rest_mu[p:] = 0.0
        self.goal = rest_mu[:p].copy()
        self._rest = self._resting(rest_mu, 0.5 * (rest_q + rest_q.T))
        self._plans: dict[int, Plan] = {}
        self.plan(int(np.argmax(model.priors)))  # the usual start: ready before the first rollout

    # -- planning -------------------------------------------------------------------------
    def start_states(self, x0: np.ndarray) -> np.ndarray:
        """``(B,)`` the state each start ``x0 (B, P)`` begins in: the most probable under the
        priors and the states' position densities."""
        z = np.einsum("bp,kpq->bkq", x0, self._pos_prec) - np.einsum("kp,kpq->kq", self.mu[:, :self.p],
                                                                      self._pos_prec)[None]
        log_n = -0.5 * np.einsum("bkq,bkq->bk", z, z) + self._pos_logdet - 0.5 * self.p * LOG_2PI
        with np.errstate(divide="ignore"):
            return np.argmax(np.log(self.model.priors)[None] + log_n, axis=1)

    def sequence(self, first: int) -> np.ndarray:
        """The states from ``first`` along the likeliest transitions to the end of its chain."""
        chain, seen, k = [first], {first}, first
        while k != self._ends[first] and int(self._succ[k]) not in seen:
            k = int(self._succ[k])
            chain.append(k)
            seen.add(k)
        steps = self.durations[chain].copy()
        # The last state is where the demonstrations rest (often absorbing, a near-infinite
        # expected duration): the plan reaches it in a typical state's time and rests there.
        steps[-1] = int(np.median(steps[:-1])) if len(chain) > 1 else min(steps[-1], 100)
        return np.repeat(np.array(chain), steps)

    def plan(self, first: int) -> Plan:
        """The feedback of a reproduction that starts in state ``first`` (cached)."""
        if first not in self._plans:
            states = self.sequence(first)
            self._plans[first] = self._riccati(states)
        return self._plans[first]

    def _riccati(self, states: np.ndarray) -> Plan:
        a, b, r = self.a, self.b, self.r
        big_p, small_p, gain, ff = self._rest
        n = len(states)
        gains, feedforward = np.empty((n + 1, self.p, 2 * self.p)), np.empty((n + 1, self.p))
        gains[n], feedforward[n] = gain, ff
        for t in range(n - 1, -1, -1):
            s = states[t]
            gains[t], feedforward[t], big_p, small_p = _backward(big_p, small_p, self.precision[s], self.mu[s], a, b, r)
        return Plan(states, gains, feedforward)

    def _resting(self, mu: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The recursion's fixed point for resting on ``mu (2P,)`` (velocity zero) with precision
        ``q``: the stationary Riccati solution ``P`` (discrete algebraic Riccati equation), the
        ``p`` with ``p = q mu + (A - B K)^T p``, and the gain and feedforward. The plan hands
        over to it without a jolt."""
        a, b, r = self.a, self.b, self.r
        big_p = solve_discrete_are(a, b, q, r)
        big_p = 0.5 * (big_p + big_p.T)
        factor = cho_factor(r + b.T @ big_p @ b)
        gain = cho_solve(factor, b.T @ big_p @ a)
        closed = a - b @ gain
        small_p = np.linalg.solve(np.eye(len(a)) - closed.T, q @ mu)
        return big_p, small_p, gain, cho_solve(factor, b.T @ small_p)

    # -- reproduction ---------------------------------------------------------------------
    def rollout(self, x0: np.ndarray, dx0: np.ndarray, n_steps: int, perturb: dict[int, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(x, dx (n+1, B, P), h (n+1, B, K), kp (n+1, B))`` from ``x0``, ``dx0 (B, P)``:
        ``h`` is the planned state (one-hot), ``kp`` the mean position gain (1/s^2)."""
        b, p = x0.shape
        k = len(self.mu)
        firsts = self.start_states(x0)
        plans = [self.plan(int(f)) for f in firsts]
        xs, dxs = np.empty((n_steps + 1, b, p)), np.empty((n_steps + 1, b, p))
        hs, kps = np.zeros((n_steps + 1, b, k)), np.zeros((n_steps + 1, b))
        # Per step and start: the gains stacked (a start past its plan rests).
        index = [np.minimum(np.arange(n_steps + 1), len(pl.states)) for pl in plans]
        gains = np.stack([pl.gains[i] for pl, i in zip(plans, index)], 1)          # (n+1, B, P, 2P)
        ff = np.stack([pl.feedforward[i] for pl, i in zip(plans, index)], 1)        # (n+1, B, P)
        state = np.stack([np.append(pl.states, pl.states[-1])[i] for pl, i in zip(plans, index)], 1)
        hs[np.arange(n_steps + 1)[:, None], np.arange(b)[None], state] = 1.0
        kps[:] = np.trace(gains[..., :p], axis1=2, axis2=3) / p
        z = np.hstack([x0, dx0])[:, :, None]  # (B, 2P, 1): one matmul with the gains per step
        x, dx = z[:, :p, 0], z[:, p:, 0]
        gains *= -self.dt  # the velocity change per step: dx += dt (k - K z)
        ff *= self.dt
        for t in range(n_steps + 1):
            if t in perturb:
                x += perturb[t]
            xs[t], dxs[t] = x, dx
            if t == n_steps:
                break
            dx += np.matmul(gains[t], z)[:, :, 0]
            dx += ff[t]
            x += self.dt * dx  # semi-implicit Euler, as the model of the recursion
        return xs, dxs, hs, kps


def _backward(big_p: np.ndarray, small_p: np.ndarray, q: np.ndarray, mu: np.ndarray, a: np.ndarray,
              b: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step of the tracking Riccati recursion: from the value ``z'Pz - 2 z'p`` of the next
    step to the gain ``K``, feedforward ``k`` (``u = -K z + k``) and this step's ``P``, ``p``."""
    pb = big_p @ b
    # (R + B'PB) is positive definite and P x P: one solve for gain and feedforward together.
    both = np.linalg.solve(r + b.T @ pb, np.hstack([pb.T @ a, (b.T @ small_p)[:, None]]))
    gain, ff = both[:, :-1], both[:, -1]
    closed = a - b @ gain
    new_p = q + a.T @ big_p @ closed
    return gain, ff, 0.5 * (new_p + new_p.T), q @ mu + closed.T @ small_p
