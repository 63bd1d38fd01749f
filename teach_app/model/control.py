"""Reproduction: GMR weighted by the HMM forward variable inside an acceleration controller.

Everything a control step needs is precomputed once per model (and per landmark layout):
the precision factors of the position blocks, and the per-state regressions stacked into one
matrix, so that a step is a handful of small matmuls on a ``(B, ...)`` batch of start points.
No factorisation happens inside a step, except the P x P solve of the product of Gaussians
when several landmark frames are fused.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from teach_app.model.frames import TaskFrame
from teach_app.model.gaussian import LOG_2PI, precision_cholesky, product, regression
from teach_app.model.guard import Region, guard_rollout
from teach_app.model.hmm import HMM
from teach_app.model.tp_hmm import TPHMM
from teach_app.model._adaptive_gain import GAIN, GAIN_MARGIN, GAIN_REACH, gain_fraction, log_likelihood_range
from teach_app.model._goal import goal_attractor as _goal_attractor
from teach_app.model._lean_rollout import lean_layout, rollout_one
from teach_app.model._rollout_inputs import rollout_inputs
from teach_app.model._start_offset import StartFrame, goal_distances
from teach_app.model._tracking import StateTracker

#: The paper's exact form (Calinon et al. 2009, eq. 3-5): ``Reproducer(model, ..., **PAPER)``.
PAPER = {"controller": "extended", "position_target": "conditional", "emission_weight": 1.0,
         "forward_pull": False, "start_offset": False, "frame_gain": "min", "goal_attractor": False,
         "gain": "paper"}

#: Default exponent on the position densities in the forward variable, chosen by measurement
#: (docs/method.md section 3; numbers in docs/benchmarks.md): with one model (positions seen
#: through the start offset, so on the demonstrations' distribution) and per frame when fusing
#: landmark frames (under a new layout a frame sees positions off its demonstrations wherever
#: it does not constrain the motion, so its densities must weigh little).
EMISSION_WEIGHT = 0.1
EMISSION_WEIGHT_FRAMES = 0.03

#: Defaults of ``start_offset`` and ``frame_gain`` (docs/method.md section 3; numbers in docs/benchmarks.md).
START_OFFSET = True
FRAME_GAIN = "max"

#: Default of ``forward_pull`` (docs/method.md section 3; numbers in docs/benchmarks.md).
FORWARD_PULL = True

#: Default of ``goal_attractor`` with one model (docs/peers.md): HMM-GMR has no convergence
#: guarantee, and without it a reproduction settles beside the goal (0.6 cm on the reaching
#: task). Not with landmark frames: there a frame in which the demonstrations ended in
#: varying places would pull towards their average (measured: 4 cm off B on one layout of
#: ``bench fidelity``, against 0.7 cm worst without), and the fusion already stops on B.
GOAL_ATTRACTOR = True

#: How often a rollout asks its ``stop`` whether it may end (steps): a check reads the steps
#: since the last one, so it costs about what a step does.
STOP_EVERY = 16

#: Added to the predicted state distribution so that a start point far from every state's
#: successors still gets finite, normalisable weights (it then falls back to plain GMR).
_PRED_FLOOR = 1e-300


@dataclass
class Rollout:
    """A reproduction: ``x (n+1, P)`` positions, ``dx (n+1, P)`` velocities, ``h (n+1, K)`` the
    forward variable of the first model, ``kp (n+1,)`` the position gain used at each step.
    With several start points every array has a leading batch axis ``B``."""

    x: np.ndarray
    dx: np.ndarray
    h: np.ndarray
    kp: np.ndarray
    #: With a ``region`` (or a TPHMM's goal): the step the hand stopped at, else None, and a
    #: sentence for the user when it stopped or missed its goal, else None (one per start with
    #: a batch). See :func:`teach_app.model.guard.guard`.
    stop_step: int | None | list = None
    message: str | None | list = None


@dataclass
class _StateBank:
    """One model's states in world coordinates, arranged for a control step."""

    priors: np.ndarray        # (K,)
    trans: np.ndarray         # (K, K)
    log_norm: np.ndarray      # (K,) log of the position densities' normalisers
    w_x: np.ndarray           # (P, K * 2P): per state [precision factor | velocity regression^T]
    c_x: np.ndarray           # (K * 2P,)
    w_dx: np.ndarray          # (P, K * P): position-given-velocity regression^T
    c_dx: np.ndarray          # (K * P,)
    mu_x: np.ndarray          # (K, P) the position densities' centres
    target_x: np.ndarray      # (K, P) the position target per state: mu_x, or the goal where motions end
    cov_dx: np.ndarray        # (K, P, P) Cov[dx | x] per state
    cov_x: np.ndarray         # (K, P, P) Cov[x | dx] per state
    l_max: float              # best log-density the model can give a position
    l_min: float              # worst over the workspace
    l_top: float              # the gain is 0 above this log-density: l_max (paper), less a margin
    inv_range: float          # 1 / the log-density span over which the gain rises to kp_max
    emission_weight: float = 1.0  # exponent on the position densities in the forward variable
    # With the prediction floor: h (A + f) = h A + f for a normalised h, so the floor comes
    # with the product.
    priors_floored: np.ndarray = field(init=False)
    trans_floored: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.priors_floored = self.priors + _PRED_FLOOR
        self.trans_floored = self.trans + _PRED_FLOOR

    @classmethod
    def build(cls, model: HMM, pos: list[int], vel: list[int], l_range: tuple[float, float],
              emission_weight: float = 1.0, attractor_dt: float | None = None, *, gain: str = GAIN) -> _StateBank:
        k, p = len(model.means), len(pos)
        mu_x = model.means[:, pos]
        prec, log_det = precision_cholesky(model.covs[:, pos][:, :, pos])
        a_v, b_v, cov_dx = regression(model.means, model.covs, pos, vel)
        finals = getattr(model, "finals", None)
        target_x = mu_x
        if attractor_dt is not None and finals is not None and np.max(finals) > 0:
            a_v, b_v, cov_dx, target_x = _goal_attractor(model, pos, vel, a_v, b_v, cov_dx, finals, attractor_dt)
        a_x, b_x, cov_x = regression(model.means, model.covs, vel, pos)
        w_x = np.concatenate([prec, np.swapaxes(a_v, 1, 2)], axis=2)           # (K, P, 2P)
        c_x = np.concatenate([-np.einsum("kp,kpq->kq", mu_x, prec), b_v], axis=1)  # (K, 2P)
        return cls(
            priors=model.priors.copy(), trans=model.trans.copy(),
            log_norm=log_det - 0.5 * p * LOG_2PI,
            w_x=np.ascontiguousarray(w_x.transpose(1, 0, 2).reshape(p, k * 2 * p)), c_x=c_x.reshape(-1),
            w_dx=np.ascontiguousarray(np.swapaxes(a_x, 1, 2).transpose(1, 0, 2).reshape(p, k * p)),
            c_dx=b_x.reshape(-1), mu_x=mu_x, target_x=np.ascontiguousarray(target_x), cov_dx=cov_dx, cov_x=cov_x,
            l_max=l_range[1], l_min=l_range[0], l_top=l_range[1] - (GAIN_MARGIN if gain == "margin" else 0.0),
            inv_range=1.0 / max((l_range[1] - l_range[0]) * (GAIN_REACH if gain == "margin" else 1.0), 1e-12),
            emission_weight=emission_weight)

    def weights(self, x: np.ndarray, h_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Forward variable ``h (B, K)``, per-state velocity estimates ``(B, K, P)`` and the
        log-likelihood ``L(x) = max_k log N(x; mu_k^x, Sigma_k^x)`` ``(B,)`` at positions ``x (B, P)``."""
        b, p = x.shape
        s = x @ self.w_x
        s += self.c_x
        s = s.reshape(b, -1, 2, p)
        z = s[:, :, 0]
        log_n = np.vecdot(z, z)  # (about half an einsum's cost here)
        log_n *= -0.5
        log_n += self.log_norm
        top = log_n.max(1)
        log_n -= top[:, None]
        if self.emission_weight != 1.0:
            log_n *= self.emission_weight
        like = np.exp(log_n, out=log_n)
        h = np.repeat(self.priors_floored[None], b, 0) if h_prev is None else h_prev @ self.trans_floored
        h *= like
        h /= h.sum(1)[:, None]
        return h, s[:, :, 1], top


class Reproducer:
    """Reproductions of a learned motion from any start point.

    Parameters
    ----------
    model : an :class:`HMM` over ``[position, velocity]``; or ``{frame_name: HMM}`` with
        ``frames={frame_name: TaskFrame}`` giving each landmark's pose *for this reproduction*
        (each model is learned on data expressed in its frame, their regressions fused at
        every step); or a :class:`~teach_app.model.tp_hmm.TPHMM` with ``frames``: its states
        are fused once for these poses (:meth:`TPHMM.fused`) and reproduced as one world HMM.
    pos_dims, vel_dims : which model dimensions are the position and the velocity (P each).
    dt : control period in seconds.
    controller : "extended" (the acceleration controller of the paper's eq. 3-5; its position
        target and gains are the options below), "basic" (Euler on GMR velocity), or "lqr" (one
        model: minimal-intervention tracking of its state sequence,
        :class:`~teach_app.model._tracking.StateTracker`, ``lqr_bandwidth`` rad/s for a typical
        state; the forward variable, GMR and the gain options are then unused). Default: "lqr"
        for a TPHMM (the paper's controller on fused states misses moved landmarks:
        docs/landmarks.md), "extended" otherwise.
    kp_max : largest position gain (1/s^2). Default: with ``position_target="mean"``, ``1/dt^2``
        (with the default ``kv = 1/dt``, half the gain at which the discrete position loop
        ``1 - dt^2 kP`` leaves the unit circle; another ``kv`` changes that loop, so give
        ``kp_max`` with it); with "conditional", half the largest gain for which every state's
        discretised closed loop stays within the least stable state's spectral radius.
    kv : velocity gain (1/s); default ``1/dt`` as in the paper.
    position_target : "mean" (default: x_hat = sum_i h_i mu_i^x) or "conditional" (the paper:
        x_hat = E[x | dx]).
    emission_weight : exponent beta on the position densities in the forward variable,
        ``h_t ~ (h_{t-1} A) N(x_t)^beta``; 1 is the paper's HMM. Below 1 the transitions carry
        more weight: a reproduction that starts at rest leaves its first state, and one that
        strays keeps its place in the sequence instead of jumping to the nearest state. Far
        from the demonstrations (and at the start, where chains of motion alternatives lie
        apart) the positions still decide. Default (None): :data:`EMISSION_WEIGHT` with one
        model, :data:`EMISSION_WEIGHT_FRAMES` per frame when landmark frames are fused.
        ``**PAPER`` restores the paper's form.
    forward_pull : the part of the position error that pulls back against the desired velocity
        is scaled by ``ref^2 / (|v|^2 + ref^2)`` (``v`` the desired velocity, ``ref`` a fifth of
        the fastest state's mean speed): faded out while the motion is fast, whole as it
        stops (to stop on the goal). It keeps the reproduction on the demonstrated path without
        holding it at the current states' centres (a false resting point when the forward
        variable lags).
    start_offset : (one model) reproduce in a frame that carries the start point's offset from
        the model's start (the forward variable's state centres at the start) and lets it go
        as the reproduction approaches the goal (the centre of the state that ends the start's
        chain), in proportion to the remaining distance: the demonstrations' own variability
        is such an offset that shrinks to the goal. GMR and the forward variable see the
        position minus the remaining offset; the frame's own velocity is added.
    frame_gain : (landmark frames) the gain follows the frame that explains the position worst
        ("max", default) or best ("min").
    goal_attractor : in the states where the demonstrations end (``HMM.finals``), the velocity
        field and the position target become a stable attractor on the goal, where the
        demonstrations ended (``HMM.ends``; for a model without them, the state's position
        given zero velocity), so the reproduction ends on the end of the chain the forward
        variable follows; motion alternatives keep their own goals (docs/method.md section 3's
        "last state as an attractor"). Default (None): :data:`GOAL_ATTRACTOR` with one model,
        off when landmark frames are fused.
    gain : the adaptive position gain's shape, ``kP(x) = kp_max clip((L_top - L(x)) / R, 0, 1)``:
        "margin" or "paper" (``L_top = L_max``, ``R = L_max - L_min``; see
        ``model/_adaptive_gain.py``). Default (None): "margin" with one model, "paper" per frame
        when landmark frames are fused (each frame sees positions off its demonstrations
        wherever it does not constrain the motion, so a frame's margin gain would pull towards
        states the motion has no reason to visit).
    workspace : ``(lo (P,), hi (P,))`` box used for L_min of the adaptive gain (default: the
        box of the states' centres with ``gain="margin"``, the paper's box with "paper").
    region : a :class:`~teach_app.model.guard.Region` (world positions): the hand stops where
        it would leave it, and the rollout's ``message`` says why; with a TPHMM, a goal outside
        the region stops it at the start, and an end more than 2 cm from the goal is reported.
        Default None: no bound.
    """

    def __init__(self, model: HMM | TPHMM | Mapping[str, HMM], *, pos_dims, vel_dims, dt: float,
                 controller: str | None = None, kp_max: float | None = None, frames: Mapping[str, TaskFrame] | None = None,
                 kv: float | None = None, position_target: str = "mean",
                 emission_weight: float | None = None, goal_attractor: bool | None = None,
                 forward_pull: bool = FORWARD_PULL, start_offset: bool = START_OFFSET,
                 frame_gain: str = FRAME_GAIN,
                 workspace: tuple[np.ndarray, np.ndarray] | None = None, gain: str | None = None,
                 lqr_bandwidth: float | None = None, region: Region | None = None) -> None:
        if controller is None:  # chosen by measurement (docs/landmarks.md)
            controller = "lqr" if isinstance(model, TPHMM) else "extended"
        if controller not in ("extended", "basic", "lqr"):
            raise ValueError(f"controller must be 'extended', 'basic' or 'lqr', got {controller!r}")
        if position_target not in ("conditional", "mean"):
            raise ValueError(f"position_target must be 'conditional' or 'mean', got {position_target!r}")
        if gain is None:
            gain = GAIN if isinstance(model, (HMM, TPHMM)) or len(model) == 1 else "paper"
        if gain not in ("margin", "paper"):
            raise ValueError(f"gain must be 'margin' or 'paper', got {gain!r}")
        if frame_gain not in ("max", "min"):
            raise ValueError(f"frame_gain must be 'max' or 'min', got {frame_gain!r}")
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.pos_dims, self.vel_dims = [int(i) for i in pos_dims], [int(i) for i in vel_dims]
        if len(self.pos_dims) != len(self.vel_dims):
            raise ValueError("pos_dims and vel_dims must have the same length")
        self.dt, self.controller, self.position_target = float(dt), controller, position_target
        self.kv = 1.0 / self.dt if kv is None else float(kv)
        # The step's short form dx = vel + dt kP err is exact for kv = 1/dt, given or not.
        self._kv_default = abs(self.kv * self.dt - 1.0) < 1e-12
        #: A TPHMM fused for ``frames`` (:class:`~teach_app.model.tp_hmm.Fused`), else None.
        self.fused = model.fused(frames, self.pos_dims, self.vel_dims) if isinstance(model, TPHMM) else None
        if self.fused is not None:  # a step then runs on a plain HMM in the world
            model, frames = self.fused.world, None
        if isinstance(model, HMM):
            models, frames = {"world": model}, {"world": TaskFrame.identity(len(self.pos_dims))}
        else:
            models = dict(model)
            if frames is None or set(frames) != set(models):
                raise ValueError("with several models, frames must give a TaskFrame for each model's name: "
                                 f"models {sorted(models)}, frames {sorted(frames or {})}")
        if controller == "lqr" and len(models) != 1:
            raise ValueError('controller="lqr" tracks one model\'s states: pass an HMM, or a TPHMM with frames '
                             "(per-frame models are fused step by step and have no states to track)")
        self.models = models
        self.frames = dict(frames)
        if emission_weight is None:
            emission_weight = EMISSION_WEIGHT if len(models) == 1 else EMISSION_WEIGHT_FRAMES
        if not 0.0 < emission_weight <= 1.0:
            raise ValueError(f"emission_weight must be in (0, 1], got {emission_weight}")
        self.emission_weight = float(emission_weight)
        if goal_attractor is None:
            goal_attractor = GOAL_ATTRACTOR and len(models) == 1
        self.goal_attractor, self.gain = bool(goal_attractor), gain
        self.forward_pull = bool(forward_pull)
        self.start_offset, self.frame_gain = bool(start_offset), frame_gain
        self.kp_max = self._default_kp_max() if kp_max is None else float(kp_max)
        self._banks = [
            _StateBank.build(self.frames[name].model_to_world(m, self.pos_dims, self.vel_dims),
                             self.pos_dims, self.vel_dims,
                             log_likelihood_range(m, self.pos_dims, workspace if len(models) == 1 else None, gain),
                             self.emission_weight, self.dt if goal_attractor else None, gain=gain)
            for name, m in models.items()]
        bank, first = self._banks[0], next(iter(models.values()))
        offset = self.start_offset and len(self._banks) == 1
        #: Each state's distance to its goal (start offset with one model), else None.
        self._to_goal = goal_distances(bank.mu_x, bank.trans, getattr(first, "finals", None)) if offset else None
        # The offset is let go no faster than the forward variable leaves a state (a far start
        # would otherwise drop it in a few steps, at a huge frame velocity).
        self._max_drop = float(np.mean(1.0 - np.diag(bank.trans))) if offset else None
        fits = len(self._banks) == 1 and controller == "extended" and position_target == "mean" and self._kv_default
        self._lean = lean_layout(bank, self._to_goal) if fits else None
        # The speed below which the desired velocity is taken as "stopping" (forward_pull):
        # a fifth of the fastest state's mean speed.
        self._speed_ref = 0.2 * float(np.linalg.norm(first.means[:, self.vel_dims], axis=1).max()) + 1e-12
        self.region = region
        goal = None if self.fused is None else self.fused.goal
        self._tracker = None if controller != "lqr" else StateTracker(
            first, self.pos_dims, self.vel_dims, self.dt, goal=goal,
            **({} if lqr_bandwidth is None else {"bandwidth": lqr_bandwidth}))

    def _default_kp_max(self) -> float:
        from teach_app.model.analysis import max_stable_kp

        if self.position_target == "mean":
            return 1.0 / self.dt**2
        bounds = [max_stable_kp(m.means, m.covs, self.pos_dims, self.vel_dims, kv=self.kv, dt=self.dt)
                  for m in self.models.values()]
        return 0.5 * float(min(bounds))

    # -- rollouts ----------------------------------------------------------------------------
    def rollout(self, x0: np.ndarray, n_steps: int, *, dx0: np.ndarray | None = None,
                perturb: Mapping[int, np.ndarray] | None = None,
                stop: Callable[[int, np.ndarray, np.ndarray], bool] | None = None) -> Rollout:
        """Reproduce from ``x0 (P,)`` (or ``(B, P)`` start points at once) for ``n_steps`` steps.

        ``dx0`` defaults to zero. ``perturb`` maps a step index to a displacement ``(P,)`` or
        ``(B, P)`` added to the position at that step, before that step's command. With a
        ``region`` (or a TPHMM's goal) the rollout is checked by
        :func:`~teach_app.model.guard.guard`: the hand stops where it would leave the region
        (moving further out; a push outside that comes back is let be).

        ``stop(t, dx, h)``, for ``(B, P)`` start points with the paper's or the basic controller
        and no region (:attr:`can_stop`), is called every :data:`STOP_EVERY` steps with the
        velocities ``dx (t + 1, B, P)`` and forward variables ``h (t + 1, B, K)`` so far (time
        first; views, valid during the call); when it returns True the rollout ends at step
        ``t``. The steps before are those of the whole rollout.
        """
        if stop is not None and not (self.can_stop and np.ndim(x0) == 2):
            raise ValueError("stop= needs (B, P) start points and a reproducer without a region, a TPHMM's "
                             "goal or the LQR tracker (Reproducer.can_stop)")
        out = self._rollout(x0, n_steps, dx0, perturb, stop)
        if self.region is None and self.fused is None:
            return out
        goal, note = (None, None) if self.fused is None else (self.fused.goal_position, self.fused.note)
        x, dx, stop_step, message = guard_rollout(out.x, out.dx, self.region, goal, note, pushed=perturb or ())
        return Rollout(x, dx, out.h, out.kp, stop_step, message)

    @property
    def can_stop(self) -> bool:
        """Whether :meth:`rollout` takes ``stop`` (the step-by-step controllers, no guard)."""
        return self._tracker is None and self.region is None and self.fused is None

    def _rollout(self, x0: np.ndarray, n_steps: int, dx0: np.ndarray | None,
                 perturb: Mapping[int, np.ndarray] | None,
                 stop: Callable[[int, np.ndarray, np.ndarray], bool] | None = None) -> Rollout:
        single = np.ndim(x0) == 1
        x, dx, n_steps, perturb = rollout_inputs(x0, n_steps, dx0, perturb, len(self.pos_dims))
        b, p = x.shape
        if self._tracker is not None:
            xs, dxs, hs, kps = self._tracker.rollout(x, dx, n_steps, perturb)
            out = Rollout(xs.transpose(1, 0, 2), dxs.transpose(1, 0, 2), hs.transpose(1, 0, 2), kps.T)
            return Rollout(out.x[0], out.dx[0], out.h[0], out.kp[0]) if single else out
        if single and self._lean is not None:
            # Same arithmetic, a third of the numpy calls (the step's cost is their overhead).
            return self._lean_rollout(x[0], dx[0], n_steps, perturb)
        xs, dxs = np.empty((n_steps + 1, b, p)), np.empty((n_steps + 1, b, p))
        hs_out = np.empty((n_steps + 1, b, len(self._banks[0].priors)))
        kps = np.zeros((n_steps + 1, b))
        step = self._single_step if len(self._banks) == 1 else self._fused_step
        hs: list[np.ndarray | None] = [None] * len(self._banks)
        start = StartFrame.at(self._banks[0], x, self._to_goal) if self._to_goal is not None else None
        extended = self.controller == "extended"
        dt, kv, kp_max = self.dt, self.kv, self.kp_max
        for t in range(n_steps + 1):
            if t in perturb:
                x = x + perturb[t]
            vel, pos, fraction, hs = step(x, dx, hs, start)
            if not extended:
                dx = vel
            xs[t], dxs[t], hs_out[t] = x, dx, hs[0]
            if t == n_steps:
                break
            if stop is not None and t and t % STOP_EVERY == 0 and stop(t, dxs[:t + 1], hs_out[:t + 1]):
                n_steps = t
                xs, dxs, hs_out, kps = xs[:t + 1], dxs[:t + 1], hs_out[:t + 1], kps[:t + 1]
                break
            if extended:
                kp = kp_max * fraction
                kps[t] = kp
                # Semi-implicit Euler: with kv = 1/dt and kp = 0 this is exactly the basic one.
                correction = self._correction(pos - x, vel)
                if self._kv_default:  # dx + dt (vel - dx) / dt = vel
                    correction *= (dt * kp)[:, None]
                    dx = vel + correction
                else:
                    dx = dx + dt * ((vel - dx) * kv + correction * kp[:, None])
            x = x + dt * dx
        if extended:
            kps[n_steps] = kp_max * fraction
        out = Rollout(xs.transpose(1, 0, 2), dxs.transpose(1, 0, 2), hs_out.transpose(1, 0, 2), kps.T)
        if single:
            out = Rollout(out.x[0], out.dx[0], out.h[0], out.kp[0])
        return out

    def _lean_rollout(self, x0: np.ndarray, dx0: np.ndarray, n_steps: int, perturb: dict) -> Rollout:
        p = len(x0)
        offset = {}
        if self._to_goal is not None:
            f = StartFrame.at(self._banks[0], x0[None], self._to_goal)
            offset = dict(delta=f.delta[0], inv_r0=float(f.inv_r0[0]), max_drop=self._max_drop)
        x, dx, h, kp = rollout_one(self._lean, x0, dx0, n_steps, dt=self.dt, kp_max=self.kp_max,
                                   speed_ref=self._speed_ref if self.forward_pull else None,
                                   perturb={t: v.reshape(p) for t, v in perturb.items()}, **offset)
        return Rollout(x, dx, h, kp)

    def _correction(self, err: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """The position error the gain acts on: all of it, or with ``forward_pull`` without the
        part that pulls back against the desired velocity (faded out as that velocity goes
        to zero, where the whole pull is needed to stop on the goal)."""
        if not self.forward_pull:
            return err
        # (err . vel / |vel|^2) * fade with fade = |vel|^2 / (|vel|^2 + ref^2):
        pull = np.minimum(np.vecdot(err, vel), 0.0)
        pull /= np.vecdot(vel, vel) + self._speed_ref**2
        err -= pull[:, None] * vel
        return err

    def _single_step(self, x: np.ndarray, dx: np.ndarray, hs: list[np.ndarray | None], start: StartFrame | None = None):
        bank = self._banks[0]
        h, state_vel, like = bank.weights(x if start is None else x - start.shift, hs[0])
        vel = np.vecmat(h, state_vel)
        pos = h @ bank.target_x if self.position_target == "mean" else np.vecmat(h, self._state_positions(bank, dx))
        if start is not None:
            # The offset left is the share of the distance to the goal still to go under the
            # forward variable, never growing back; the frame's own motion adds its velocity.
            left = h @ self._to_goal
            left *= start.inv_r0
            np.minimum(start.s, left, out=left)
            np.maximum(left, start.s - self._max_drop, out=left)
            vel += ((left - start.s) / self.dt)[:, None] * start.delta
            start.s = left
            start.shift = left[:, None] * start.delta
            pos += start.shift
        return vel, pos, gain_fraction(bank.l_top, bank.inv_range, like), [h]

    def _state_positions(self, bank: _StateBank, dx: np.ndarray) -> np.ndarray:
        if self.position_target == "conditional":
            return (dx @ bank.w_dx + bank.c_dx).reshape(len(dx), -1, dx.shape[1])
        return np.broadcast_to(bank.target_x, (len(dx),) + bank.target_x.shape)

    def _fused_step(self, x: np.ndarray, dx: np.ndarray, hs: list[np.ndarray | None], start: None = None):
        """Every frame's GMR as a Gaussian in the world, fused by a product of Gaussians. The gain
        follows the frame that explains the position worst (``frame_gain="max"``: any frame's
        constraint missed pulls back) or best ("min")."""
        # ``start`` is unused (no start offset with several frames): it is there because
        # rollout calls this and _single_step through the same variable.
        vel_means, vel_covs, pos_means, pos_covs, fractions, new_h = [], [], [], [], [], []
        for bank, h_prev in zip(self._banks, hs):
            h, state_vel, like = bank.weights(x, h_prev)
            state_pos = self._state_positions(bank, dx)
            vel = np.einsum("bk,bkp->bp", h, state_vel)
            pos = np.einsum("bk,bkp->bp", h, state_pos)
            vel_means.append(vel)
            pos_means.append(pos)
            vel_covs.append(_mixture_cov(h, state_vel, vel, bank.cov_dx))
            pos_covs.append(_mixture_cov(h, state_pos, pos, bank.cov_x))
            fractions.append(gain_fraction(bank.l_top, bank.inv_range, like))
            new_h.append(h)
        vel, _ = product(np.stack(vel_means, 1), np.stack(vel_covs, 1))
        pos, _ = product(np.stack(pos_means, 1), np.stack(pos_covs, 1))
        gain = np.max if self.frame_gain == "max" else np.min
        return vel, pos, gain(fractions, axis=0), new_h


def _mixture_cov(h: np.ndarray, state_means: np.ndarray, mean: np.ndarray, state_covs: np.ndarray) -> np.ndarray:
    """Moment-matched covariance ``(B, P, P)`` of a mixture with weights ``h (B, K)``."""
    second = np.einsum("bk,kpq->bpq", h, state_covs) + np.einsum("bk,bkp,bkq->bpq", h, state_means, state_means)
    cov = second - np.einsum("bp,bq->bpq", mean, mean)
    return 0.5 * (cov + np.swapaxes(cov, 1, 2))
