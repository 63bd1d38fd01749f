"""The DMP baseline of the paper's section V (docs/method.md section 6).

A dynamic movement primitive drives a spring-damper towards the goal with a forcing term that
depends only on a phase ``s``, not on the state::

    ddx = kP (g - x) - kV dx + f(s),   f(s) = s sum_j h_j(s) w_j,   ds/dt = -alpha s,  s(0) = 1

with ``h_j`` normalised Gaussian kernels centred at phases ``c_j`` (equal widths in ``log s``) and ``kP = kV^2 / 4`` (critical damping).
Equivalently ``ddx = kP (y(s) - x) - kV dx`` with the moving attractor ``y(s) = g + f(s) / kP``;
kernel j pulls towards ``g + c_j w_j / kP`` at its own phase (``centres_``): the "centres learned
by regression" of the paper. The factor ``s`` (Ijspeert et al.) makes the forcing fade after
the motion, so the primitive comes to rest on the goal instead of on the last kernel's point
(without it, LASA shapes drift up to 13 units off the target after the demonstrated duration). Because the phase runs with
time whatever happens to the state, a perturbed DMP is pulled back towards where it *should
be by now*, not towards the rest of the motion: the problem the HMM forward variable avoids.

The weights are learned from the demonstrations' accelerations by least squares on the forcing
term. Shapes: ``P`` position dimensions, ``T`` samples, ``B`` start points, ``J`` kernels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

#: The phase reaches this value at the end of the (mean) demonstration when ``alpha`` is None.
PHASE_END = 0.01


@dataclass
class DMPRollout:
    """A DMP reproduction: ``x (n+1, P)``, ``dx (n+1, P)``, phase ``s (n+1,)`` (with a batch of
    start points ``x`` and ``dx`` get a leading ``B`` axis, like the Reproducer's Rollout)."""

    x: np.ndarray
    dx: np.ndarray
    s: np.ndarray


def _differences(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocities and accelerations consistent with the semi-implicit Euler rollout.

    The rollout does ``dx+ = dx + dt ddx; x+ = x + dt dx+``, so ``dx_t = (x_t - x_t-1) / dt``
    (``dx_0 = 0``: demonstrations start at rest, like a rollout's default ``dx0``) and
    ``ddx_t = (dx_t+1 - dx_t) / dt`` for ``t < T - 1``. With these targets an exact forcing term
    replays the demonstration sample for sample.
    """
    dx = np.zeros_like(x)
    dx[1:] = np.diff(x, axis=0) / dt
    return dx[:-1], np.diff(dx, axis=0) / dt


class DMP:
    """Dynamic movement primitive with ``n_kernels`` phase kernels (estimator style).

    Parameters
    ----------
    n_kernels : number of kernels J (the paper uses the HMM's number of states).
    alpha : phase decay rate (1/s). ``None`` (default) sets it at fit time so that ``s`` decays
        from 1 to ``PHASE_END = 0.01`` over the mean demonstration duration ``T``:
        ``alpha = ln(100) / T``. The paper's ``alpha = 0.1`` has no stated time unit; read per
        sample it would leave the phase at 0.9^100 = 3e-5 after a 100-sample demonstration, so
        the last kernels would see no data. Tying the decay to the duration keeps every kernel
        on the motion for any sampling rate or length.
    kv : damping gain (1/s); ``kp`` defaults to ``kv**2 / 4`` (1/s^2), critically damped.
    dt : integration step (s) of :meth:`rollout`; ``None`` takes the ``dt`` given to :meth:`fit`.
    solver : ``"lstsq"`` fits the normalised-kernel sum as a whole (least squares over all
        samples); ``"lwr"`` fits each kernel's weight by its own weighted least squares
        (locally weighted regression, as in Ijspeert et al.).
    reg : ridge added to the least-squares normal equations (relative to their trace).

    Learned attributes: ``goal_ (P,)`` the mean end point, ``weights_ (J, P)``, ``centres_ (J, P)``
    (attractor point of each kernel at its own phase, ``goal_ + c_j w_j / kp``), ``phase_centres_ (J,)``, ``phase_widths_ (J,)`` (in log-phase),
    ``alpha_``, ``dt_``, ``duration_`` (s).
    """

    def __init__(self, n_kernels: int, *, alpha: float | None = None, kv: float = 20.0,
                 kp: float | None = None, dt: float | None = None, solver: str = "lstsq",
                 reg: float = 1e-9) -> None:
        if int(n_kernels) < 1:
            raise ValueError(f"n_kernels must be at least 1, got {n_kernels}")
        if alpha is not None and not alpha > 0:
            raise ValueError(f"alpha must be > 0 (1/s) or None, got {alpha}")
        if not kv > 0 or (kp is not None and not kp > 0):
            raise ValueError(f"gains must be positive, got kv={kv}, kp={kp}")
        if dt is not None and not dt > 0:
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        if solver not in ("lstsq", "lwr"):
            raise ValueError(f"solver must be 'lstsq' or 'lwr', got {solver!r}")
        self.n_kernels = int(n_kernels)
        self.alpha = alpha
        self.kv = float(kv)
        self.kp = float(kv) ** 2 / 4.0 if kp is None else float(kp)
        self.dt = dt
        self.solver = solver
        self.reg = float(reg)

    # -- phase and kernels ------------------------------------------------------------------
    def phase(self, t: np.ndarray) -> np.ndarray:
        """Phase ``s = exp(-alpha t)`` at times ``t`` (s): the exact solution of ``ds = -alpha s dt``."""
        return np.exp(-self.alpha_ * np.asarray(t, dtype=np.float64))

    def activations(self, s: np.ndarray) -> np.ndarray:
        """Normalised kernel activations ``h (N, J)`` at phases ``s (N,)`` (rows sum to 1)."""
        log_psi = self._log_kernels(s)
        # Normalise in log space: far past the last centre every psi underflows, the nearest wins.
        psi = np.exp(log_psi - log_psi.max(axis=1, keepdims=True))
        return psi / psi.sum(axis=1, keepdims=True)

    def _log_kernels(self, s: np.ndarray) -> np.ndarray:
        """``log psi_j(s) (N, J)``: Gaussians in ``log s`` around the phase centres.

        Equal widths in ``log s`` (the phase decays geometrically, so equal spacing in time is
        equal spacing in ``log s``) make the last kernel the only one left past the end of the
        motion: the primitive then rests on the last attractor point instead of drifting on
        the tails of earlier kernels, as Gaussians of a fixed width in ``s`` would.
        """
        log_s = np.log(np.maximum(np.asarray(s, dtype=np.float64).reshape(-1, 1), 1e-300))
        return -0.5 * ((log_s - np.log(self.phase_centres_)) / self.phase_widths_) ** 2

    def features(self, s: np.ndarray) -> np.ndarray:
        """Regressors ``s h_j(s)`` ``(N, J)`` of the forcing term."""
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        return s[:, None] * self.activations(s)

    def forcing(self, s: np.ndarray) -> np.ndarray:
        """Forcing term ``f(s) = s sum_j h_j(s) w_j`` ``(N, P)``."""
        return self.features(s) @ self.weights_

    # -- learning --------------------------------------------------------------------------
    def fit(self, demos_positions: Sequence[np.ndarray], dt: float) -> DMP:
        """Learn goal and kernel weights from demonstrations ``(T_m, P)`` sampled every ``dt`` s."""
        if isinstance(demos_positions, np.ndarray) and demos_positions.ndim == 2:
            demos_positions = [demos_positions]
        demos = [np.asarray(d, dtype=np.float64) for d in demos_positions]
        if not demos:
            raise ValueError("no demonstrations given: pass a list of (T, P) position arrays")
        if not dt > 0:
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        for i, d in enumerate(demos):
            if d.ndim != 2 or len(d) < 3:
                raise ValueError(f"demonstration {i} has shape {d.shape}; expected (T, P) with T >= 3")
            if not np.all(np.isfinite(d)):
                raise ValueError(f"demonstration {i} contains NaN or inf: remove or interpolate them")
        if len({d.shape[1] for d in demos}) != 1:
            raise ValueError("demonstrations have different numbers of coordinates; all must share P")
        self.dt_ = float(dt)
        self.duration_ = float(np.mean([(len(d) - 1) * dt for d in demos]))
        self.alpha_ = float(self.alpha) if self.alpha is not None else float(-np.log(PHASE_END) / self.duration_)
        self.goal_ = np.mean([d[-1] for d in demos], axis=0)
        times = np.linspace(0.0, self.duration_, self.n_kernels)
        self.phase_centres_ = self.phase(times)
        # One kernel spacing in log-phase: neighbours cross at half height, a smooth blend.
        spacing = self.alpha_ * self.duration_ / max(self.n_kernels - 1, 1)
        self.phase_widths_ = np.full(self.n_kernels, spacing)

        s, target = [], []
        for d in demos:    # a loop over demonstrations only: each is one vectorised pass
            dx, ddx = _differences(d, self.dt_)
            x = d[:-1]
            target.append(ddx - self.kp * (self.goal_ - x) + self.kv * dx)
            s.append(self.phase(np.arange(len(x)) * self.dt_))
        s, target = np.concatenate(s), np.concatenate(target)
        if self.solver == "lstsq":
            h = self.features(s)
            gram = h.T @ h
            gram += self.reg * np.trace(gram) / len(gram) * np.eye(len(gram))
            self.weights_ = np.linalg.solve(gram, h.T @ target)
        else:
            # Per kernel: minimise sum_t psi_j (f_t - s_t w_j)^2.
            psi = np.exp(self._log_kernels(s))
            total = psi.T @ s ** 2
            if np.any(total <= 1e-12):
                raise ValueError("a kernel sees no samples: use fewer kernels or longer demonstrations")
            self.weights_ = (psi.T @ (s[:, None] * target)) / total[:, None]
        self.centres_ = self.goal_ + self.phase_centres_[:, None] * self.weights_ / self.kp
        return self

    # -- reproduction ----------------------------------------------------------------------
    def rollout(self, x0: np.ndarray, n_steps: int, *, dx0: np.ndarray | None = None,
                perturb: Mapping[int, np.ndarray] | None = None) -> DMPRollout:
        """Reproduce from ``x0 (P,)`` (or ``(B, P)`` start points) for ``n_steps`` steps of ``dt``.

        Same conventions as the HMM Reproducer: ``dx0`` defaults to zero; ``perturb`` maps a
        step index to a displacement ``(P,)`` or ``(B, P)`` added to the position at that step,
        before that step's command (the recorded ``x[t]`` is the displaced one). The phase and
        hence the forcing term are functions of time alone: a perturbation never changes ``s``.
        """
        if not hasattr(self, "weights_"):
            raise ValueError("this DMP is not fitted yet: call fit(demos, dt) first")
        x0 = np.asarray(x0, dtype=np.float64)
        single = x0.ndim == 1
        x = np.atleast_2d(x0).copy()
        if x.shape[1] != len(self.goal_) or not np.all(np.isfinite(x)):
            raise ValueError(f"start points must be finite with P = {len(self.goal_)} coordinates, "
                             f"got shape {x0.shape}")
        dx = np.zeros_like(x) if dx0 is None else np.broadcast_to(
            np.asarray(dx0, dtype=np.float64), x.shape).copy()
        perturb = {int(k): np.asarray(v, dtype=np.float64) for k, v in (perturb or {}).items()}
        dt = self.dt_ if self.dt is None else float(self.dt)
        s = self.phase(np.arange(n_steps + 1) * dt)
        force = self.forcing(s)                                  # (n+1, P): precomputed, time only
        xs, dxs = np.empty((n_steps + 1,) + x.shape), np.empty((n_steps + 1,) + x.shape)
        for t in range(n_steps + 1):
            if t in perturb:
                x = x + perturb[t]
            xs[t], dxs[t] = x, dx
            if t == n_steps:
                break
            dx = dx + dt * (self.kp * (self.goal_ - x) - self.kv * dx + force[t])
            x = x + dt * dx
        xs, dxs = xs.transpose(1, 0, 2), dxs.transpose(1, 0, 2)
        return DMPRollout(xs[0], dxs[0], s) if single else DMPRollout(xs, dxs, s)
