"""Per-state linear-system analysis: poles and equilibria (docs/method.md section 3).

Every HMM state i, read through Gaussian regression, is a linear system in task space:

- basic model: ``dx = M_i x + v_i`` (velocity given position), poles = eigenvalues of ``M_i``,
  equilibrium ``-M_i^-1 v_i``;
- extended model (the paper's eq. 3-5): ``ddx = (M_i x + v_i - dx) kV + (M'_i dx + v'_i - x) kP``
  with ``M'_i`` the position given the velocity, i.e. ``d[x, dx]/dt = [[0, I], [C'_i, C_i]] [x, dx]
  + const`` with ``C_i = kP M'_i - kV I`` and ``C'_i = kV M_i - kP I``; with the default
  position target (``Reproducer(position_target="mean")``: x_hat is the state's centre, whatever
  the velocity) ``M'_i = 0``;
- the same extended controller as it is actually integrated, semi-implicit Euler
  ``dx+ = dx + dt ddx; x+ = x + dt dx+``: the discrete map ``[x, dx] -> Phi_i [x, dx] + const``
  whose poles must lie in the unit disc.

Shapes: ``K`` states, ``P`` position dimensions (the velocity block has P dims too).
A state's frozen linear system is only a local picture: a rollout blends states with the
HMM weights, so per-state stability is a check of the gains, not a convergence proof.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from teach_app.model.gaussian import regression

#: Slack on ``|pole| <= 1``: a pole exactly on the unit circle (a constant coordinate, kP = 0)
#: counts as stable.
STABILITY_TOL = 1e-9
#: A continuous pole whose real part is within this of zero (1/s: an e-fold in 10 s or more,
#: longer than any demonstration) is neutral, neither converging nor diverging noticeably.
#: A state where the demonstrations rest has such poles across the motion (its velocity does
#: not depend on the position there); counting +0.01 1/s as "unstable" said nothing.
NEUTRAL = 0.1


def _dims(pos_dims: Sequence[int], vel_dims: Sequence[int], n_features: int) -> tuple[list[int], list[int]]:
    pos, vel = [int(i) for i in pos_dims], [int(i) for i in vel_dims]
    if len(pos) != len(vel) or not pos:
        raise ValueError(f"pos_dims {pos} and vel_dims {vel} must be non-empty and of equal length "
                         "(one velocity per position coordinate)")
    if set(pos) & set(vel) or any(not 0 <= i < n_features for i in pos + vel):
        raise ValueError(f"pos_dims {pos} and vel_dims {vel} must be disjoint indices in "
                         f"0..{n_features - 1} of the model's {n_features} dimensions")
    return pos, vel


def state_systems(means: np.ndarray, covs: np.ndarray, pos_dims: Sequence[int], vel_dims: Sequence[int]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``M (K, P, P)``, ``v (K, P)`` (velocity given position) and ``M' (K, P, P)``, ``v' (K, P)``
    (position given velocity) of every state of a model with ``means (K, D)``, ``covs (K, D, D)``."""
    means = np.atleast_2d(np.asarray(means, dtype=np.float64))
    covs = np.asarray(covs, dtype=np.float64).reshape(len(means), means.shape[1], means.shape[1])
    pos, vel = _dims(pos_dims, vel_dims, means.shape[1])
    m, v, _ = regression(means, covs, pos, vel)
    m2, v2, _ = regression(means, covs, vel, pos)
    return m, v, m2, v2


def basic_poles(means: np.ndarray, covs: np.ndarray, pos_dims: Sequence[int], vel_dims: Sequence[int]
                ) -> np.ndarray:
    """Poles ``(K, P)`` complex (1/s) of ``dx = M_i x + v_i``: eigenvalues of ``M_i``.

    Sorted by decreasing real part, so column 0 is each state's least stable pole.
    """
    m, _, _, _ = state_systems(means, covs, pos_dims, vel_dims)
    return _sorted(np.linalg.eigvals(m), key=np.real)


def extended_matrices(m: np.ndarray, m2: np.ndarray, *, kp: float, kv: float) -> np.ndarray:
    """``(K, 2P, 2P)`` continuous-time matrices ``[[0, I], [C'_i, C_i]]`` of the extended controller."""
    k, p, _ = m.shape
    eye = np.eye(p)
    top = np.concatenate([np.zeros((k, p, p)), np.broadcast_to(eye, (k, p, p))], axis=2)
    bottom = np.concatenate([kv * m - kp * eye, kp * m2 - kv * eye], axis=2)
    return np.concatenate([top, bottom], axis=1)


def extended_poles(means: np.ndarray, covs: np.ndarray, pos_dims: Sequence[int], vel_dims: Sequence[int],
                   *, kp: float, kv: float, position_target: str = "conditional") -> np.ndarray:
    """Poles ``(K, 2P)`` complex (1/s) of the continuous extended controller of every state,
    sorted by decreasing real part (stable when every real part is < 0). ``position_target``
    "conditional" (the paper's x_hat = E[x | dx]) or "mean" (the default controller's: the
    state's centre, ``M'_i = 0``)."""
    m, _, m2, _ = state_systems(means, covs, pos_dims, vel_dims)
    if position_target == "mean":
        m2 = np.zeros_like(m2)
    elif position_target != "conditional":
        raise ValueError(f"position_target must be 'conditional' or 'mean', got {position_target!r}")
    return _sorted(np.linalg.eigvals(extended_matrices(m, m2, kp=float(kp), kv=float(kv))), key=np.real)


def discrete_matrices(m: np.ndarray, m2: np.ndarray, kp: np.ndarray | float, *, kv: float, dt: float
                      ) -> np.ndarray:
    """Semi-implicit Euler transition matrices ``Phi (..., K, 2P, 2P)`` of the extended controller.

    With ``ddx = C' x + C dx + c``: ``dx+ = dx + dt ddx`` and ``x+ = x + dt dx+``, so
    ``Phi = [[I + dt^2 C', dt (I + dt C)], [dt C', I + dt C]]``. ``kp`` may be an array of gains
    (leading axes of the result).
    """
    kp = np.asarray(kp, dtype=np.float64)[..., None, None, None]
    k, p, _ = m.shape
    eye = np.eye(p)
    c_pos = kv * m - kp * eye          # C'
    c_vel = kp * m2 - kv * eye         # C
    vel_row = np.concatenate(np.broadcast_arrays(dt * c_pos, eye + dt * c_vel), axis=-1)
    # x+ = x + dt dx+ : the position row is [I, 0] + dt times the velocity row.
    pos_row = dt * vel_row
    pos_row[..., :, :p] += eye
    return np.concatenate([pos_row, vel_row], axis=-2)


def discrete_extended_poles(means: np.ndarray, covs: np.ndarray, pos_dims: Sequence[int],
                            vel_dims: Sequence[int], *, kp: float, kv: float, dt: float) -> np.ndarray:
    """Poles ``(K, 2P)`` complex of the extended controller as integrated (semi-implicit Euler,
    step ``dt`` seconds), sorted by decreasing modulus; stable when every ``|pole| <= 1``.

    With ``kv = 1/dt`` and ``kp = 0`` the update is the basic Euler controller
    ``x+ = x + dt (M_i x + v_i)``: the poles are then those of ``I + dt M_i`` and P zeros.
    """
    _check_step(kv, dt)
    m, _, m2, _ = state_systems(means, covs, pos_dims, vel_dims)
    return _sorted(np.linalg.eigvals(discrete_matrices(m, m2, float(kp), kv=float(kv), dt=float(dt))),
                   key=np.abs)


def spectral_radius(m: np.ndarray, m2: np.ndarray, kp: np.ndarray | float, *, kv: float, dt: float
                    ) -> np.ndarray:
    """Largest ``|pole|`` of every state's discrete extended system, ``(..., K)`` over the ``kp`` axes."""
    return np.abs(np.linalg.eigvals(discrete_matrices(m, m2, kp, kv=kv, dt=dt))).max(-1)


def max_stable_kp(means: np.ndarray, covs: np.ndarray, pos_dims: Sequence[int], vel_dims: Sequence[int],
                  *, kv: float, dt: float, kp_hi: float = 1e6, kp_lo: float = 1e-6, bound: str = "model",
                  n_grid: int = 97, n_bisect: int = 40) -> float:
    """Largest ``kp_max`` such that, for every position gain ``kP`` in ``[0, kp_max]``, every
    state's discrete extended poles (:func:`discrete_extended_poles`) stay inside ``bound``.

    The adaptive gain of the extended controller sweeps the whole interval ``[0, kP_max]``, so
    stability is required on all of it, not only at ``kP_max``: the answer is the *first* gain
    at which a state crosses the bound. It is found on a log grid of ``n_grid`` gains from
    ``kp_lo`` to ``kp_hi`` and refined by ``n_bisect`` bisections in log-gain at that crossing.

    ``bound``:

    - ``"unit"``: ``|pole| <= 1``. Answers 0.0 as soon as one state's own velocity field
      diverges at this ``dt`` (``|1 + dt eig(M_i)| > 1`` at ``kP = 0``). HMM-GMR states are
      locally divergent mid-motion (only the blending of states keeps the flow on the
      demonstrations): with K = 8 on the LASA shapes 3 to 7 states are, on all 26 shapes.
    - ``"model"`` (default): ``|pole| <= max(1, max_i rho_i(0))``: the position term may not
      make any state less stable than the least stable state of the model without it. This
      finds the high-gain sampling instability (``dt kP |eig(M'_i)|`` of order 1, ``M'`` in
      seconds), which is what blows rollouts up.
    - ``"state"``: ``|pole_i| <= max(1, rho_i(0))`` per state; strict (a gain that nudges one
      divergent state's radius up by 1e-4 fails it).

    Returns ``kp_hi`` when no gain up to ``kp_hi`` crosses the bound. The check is on each
    state's frozen linear system; a blend of states is not covered by it, so keep a margin.
    """
    _check_step(kv, dt)
    if bound not in ("unit", "model", "state"):
        raise ValueError(f"bound must be 'unit', 'model' or 'state', got {bound!r}")
    if not 0 < kp_lo < kp_hi:
        raise ValueError(f"need 0 < kp_lo < kp_hi, got kp_lo={kp_lo}, kp_hi={kp_hi}")
    m, _, m2, _ = state_systems(means, covs, pos_dims, vel_dims)
    rho0 = spectral_radius(m, m2, 0.0, kv=kv, dt=dt)
    limit = {"unit": np.ones_like(rho0), "state": np.maximum(1.0, rho0),
             "model": np.full_like(rho0, max(1.0, rho0.max()))}[bound] + STABILITY_TOL

    def ok(kp: np.ndarray) -> np.ndarray:
        return np.all(spectral_radius(m, m2, kp, kv=kv, dt=dt) <= limit, axis=-1)

    if not ok(np.zeros(1))[0]:
        return 0.0
    grid = np.geomspace(kp_lo, kp_hi, int(n_grid))
    good = ok(grid)
    if good.all():
        return float(kp_hi)
    first_bad = int(np.argmin(good))
    if first_bad == 0:
        lo, hi = 0.0, float(grid[0])
        for _ in range(n_bisect):     # below kp_lo: bisect linearly from 0
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(np.array([mid]))[0] else (lo, mid)
        return lo
    lo, hi = np.log(grid[first_bad - 1]), np.log(grid[first_bad])
    for _ in range(n_bisect):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(np.array([np.exp(mid)]))[0] else (lo, mid)
    return float(np.exp(lo))


@dataclass
class StatePoles:
    """One row of the UI's pole table: the poles of state ``state`` and whether it is stable.

    ``poles`` are continuous (1/s, stable when real parts < 0) for the "basic" and "extended"
    systems, discrete (stable when ``|pole| <= 1``) for "discrete". ``label`` says it in a
    word: "stable", "neutral" (continuous: the largest real part within :data:`NEUTRAL` of
    zero) or "unstable". ``equilibrium (P,)`` is the basic system's fixed point ``-M_i^-1 v_i``.
    """

    state: int
    system: str
    poles: np.ndarray
    stable: bool
    equilibrium: np.ndarray
    label: str = ""

    def as_dict(self) -> dict:
        return {"state": self.state, "system": self.system, "poles": self.poles.tolist(),
                "stable": self.stable, "label": self.label, "equilibrium": self.equilibrium.tolist()}


def pole_table(means: np.ndarray, covs: np.ndarray, pos_dims: Sequence[int], vel_dims: Sequence[int], *,
               system: str = "basic", kp: float = 0.0, kv: float | None = None, dt: float | None = None,
               position_target: str = "conditional") -> list[dict]:
    """One dict per state: ``state``, ``system``, ``poles`` (list of complex), ``stable``,
    ``label``, ``equilibrium`` (list of P floats). ``system`` is "basic", "extended" (needs ``kv``;
    ``position_target`` as in :func:`extended_poles`) or "discrete" (needs ``kv`` and ``dt``)."""
    if system == "basic":
        poles = basic_poles(means, covs, pos_dims, vel_dims)
    elif system == "extended":
        if kv is None:
            raise ValueError("system='extended' needs kv (usually 1/dt)")
        poles = extended_poles(means, covs, pos_dims, vel_dims, kp=kp, kv=kv, position_target=position_target)
    elif system == "discrete":
        if kv is None or dt is None:
            raise ValueError("system='discrete' needs kv and dt")
        poles = discrete_extended_poles(means, covs, pos_dims, vel_dims, kp=kp, kv=kv, dt=dt)
    else:
        raise ValueError(f"system must be 'basic', 'extended' or 'discrete', got {system!r}")
    if system == "discrete":
        stable = np.all(np.abs(poles) <= 1 + STABILITY_TOL, axis=1)
        labels = np.where(stable, "stable", "unstable")
    else:
        worst = poles.real.max(axis=1)
        stable = worst < 0
        labels = np.where(worst < -NEUTRAL, "stable", np.where(worst <= NEUTRAL, "neutral", "unstable"))
    eq = equilibria(means, covs, pos_dims, vel_dims)
    return [StatePoles(i, system, poles[i], bool(stable[i]), eq[i], str(labels[i])).as_dict()
            for i in range(len(poles))]


def equilibria(means: np.ndarray, covs: np.ndarray, pos_dims: Sequence[int], vel_dims: Sequence[int]
               ) -> np.ndarray:
    """Fixed points ``(K, P)`` of every state's basic system: ``x* = -M_i^-1 v_i``.

    A singular ``M_i`` (a line of equilibria, or none) gives the least-squares, minimum-norm
    solution of ``M_i x = -v_i``.
    """
    m, v, _, _ = state_systems(means, covs, pos_dims, vel_dims)
    out = np.empty_like(v)
    for i, (mi, vi) in enumerate(zip(m, v)):
        if np.linalg.cond(mi) < 1e12:
            out[i] = np.linalg.solve(mi, -vi)
        else:
            out[i] = np.linalg.lstsq(mi, -vi, rcond=None)[0]
    return out


#: The state graph draws ``i -> j`` when the probability of going to ``j`` once ``i`` is left is
#: above this (the paper's 0.1, on a rule that does not depend on the sampling rate).
MIN_EXIT = 0.1


def exit_probabilities(trans: np.ndarray) -> np.ndarray:
    """``(K, K)``: the probability of going to ``j`` once ``i`` is left, ``a_ij / (1 - a_ii)``
    (zero on the diagonal; a state never left has a zero row).

    Unlike ``a_ij`` itself it does not depend on the sampling rate: at 100 Hz a state lasts
    tens of steps, so every ``a_ij`` along a chain is small (0.01-0.05), while its share of
    the leaving probability is near one.
    """
    trans = np.asarray(trans, dtype=np.float64)
    off = trans * (1.0 - np.eye(len(trans)))
    leave = off.sum(1, keepdims=True)
    return np.divide(off, leave, out=np.zeros_like(off), where=leave > 1e-300)


def _check_step(kv: float, dt: float) -> None:
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    if not (np.isfinite(kv) and kv >= 0):
        raise ValueError(f"kv must be >= 0 (usually 1/dt), got {kv}")


def _sorted(values: np.ndarray, key) -> np.ndarray:
    order = np.argsort(-key(values), axis=-1, kind="stable")
    return np.take_along_axis(values, order, axis=-1)
