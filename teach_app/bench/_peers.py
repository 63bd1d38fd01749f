"""The methods ``teach-app bench peers`` compares, behind one rollout interface.

Every peer is fitted on the same demonstrations ``(T_m, 2P)`` rows ``[x, dx]`` sampled every
``dt`` seconds, and reproduces from a batch of starts: ``rollout(x0 (B, P), n_steps,
perturb={step: (B, P)}, goal=None) -> (B, n_steps + 1, P)`` positions, with the
Reproducer's conventions (``x[t]`` is recorded after the displacement of step ``t``; the
first sample is the start). ``horizon`` is a peer's own length in steps (a time-driven
primitive is made to last the demonstrations' mean duration), ``None`` when it has none.

- :class:`Ours`: :class:`teach_app.model.Reproducer` on a fitted HMM (defaults, or ``**PAPER``).
- :class:`OwnDMP`: :class:`teach_app.model.DMP` as the page's "Show DMP" builds it (as many
  kernels as the HMM has states, fitted on every demonstration).
- :class:`LibraryDMP`: movement_primitives' ``DMP`` learned from the sample-wise mean
  demonstration (its ``imitate`` takes one), with smooth scaling (Pastor et al. 2009) so a
  new start shifts the shape instead of exciting the spring; integrated by its own step.
- :class:`LibraryProMP`: movement_primitives' ``ProMP``: weights per demonstration by its
  ridge regression, their mean and covariance, conditioned on the start (and on the goal when
  one is given, and on the displaced position after a push).

The library is imported when a peer is built, so importing this module never needs it.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import numpy as np

from teach_app.model import DMP, HMM, Reproducer, resample

Pushes = Mapping[int, np.ndarray] | None


def positions(demos: Sequence[np.ndarray]) -> list[np.ndarray]:
    """The position half ``(T_m, P)`` of each ``(T_m, 2P)`` demonstration."""
    return [np.asarray(d[:, : d.shape[1] // 2], dtype=np.float64) for d in demos]


def sample_mean(demos: Sequence[np.ndarray]) -> np.ndarray:
    """The sample-wise mean path ``(T, P)`` of the demonstrations' positions, each resampled
    (evenly in time) to their mean length ``T``."""
    pos = positions(demos)
    n = int(round(np.mean([len(p) for p in pos])))
    return np.mean([resample(p, n) for p in pos], axis=0)


def _starts(x0: np.ndarray, p: int) -> np.ndarray:
    x = np.atleast_2d(np.asarray(x0, dtype=np.float64))
    if x.ndim != 2 or x.shape[1] != p:
        raise ValueError(f"start points have shape {np.shape(x0)}; pass (P,) or (B, P) with P = {p}")
    return x


def _push_table(perturb: Pushes, n_steps: int, shape: tuple[int, int]) -> np.ndarray:
    """``perturb`` as a dense ``(n_steps + 1, B, P)`` array of displacements (zeros elsewhere)."""
    table = np.zeros((n_steps + 1,) + shape)
    for step, value in (perturb or {}).items():
        if not 0 <= int(step) <= n_steps:
            raise ValueError(f"push step {step} is outside 0..{n_steps}")
        table[int(step)] += np.broadcast_to(np.asarray(value, dtype=np.float64), shape)
    return table


class Ours:
    """Our reproduction: ``Reproducer(model, **kwargs)`` on an HMM over ``[x, dx]``."""

    horizon = None

    def __init__(self, model: HMM, dt: float, **kwargs) -> None:
        p = model.means.shape[1] // 2
        self.p = p
        self.reproducer = Reproducer(model, pos_dims=list(range(p)), vel_dims=list(range(p, 2 * p)), dt=dt, **kwargs)

    def rollout(self, x0: np.ndarray, n_steps: int, perturb: Pushes = None,
                goal: np.ndarray | None = None) -> np.ndarray:
        if goal is not None:
            raise ValueError("our reproduction takes a moved landmark as a task frame, not as a goal "
                             "(Reproducer(models, frames=...))")
        return self.reproducer.rollout(_starts(x0, self.p), n_steps, perturb=perturb).x


class OwnDMP:
    """Our :class:`teach_app.model.DMP` with ``n_kernels`` kernels, fitted on every demonstration."""

    def __init__(self, demos: Sequence[np.ndarray], dt: float, n_kernels: int) -> None:
        self.dmp = DMP(max(int(n_kernels), 2)).fit(positions(demos), dt)
        self.horizon = int(round(self.dmp.duration_ / dt))

    def rollout(self, x0: np.ndarray, n_steps: int, perturb: Pushes = None,
                goal: np.ndarray | None = None) -> np.ndarray:
        x0 = _starts(x0, len(self.dmp.goal_))
        dmp = self.dmp
        if goal is not None:  # the same primitive, its spring pulling to the new goal
            dmp = copy.copy(dmp)
            dmp.goal_ = np.asarray(goal, dtype=np.float64)
        return dmp.rollout(x0, n_steps, perturb=perturb).x


class LibraryDMP:
    """movement_primitives' ``DMP`` (``n_weights`` per dimension) on the sample-wise mean."""

    def __init__(self, demos: Sequence[np.ndarray], dt: float, n_weights: int = 30,
                 smooth_scaling: bool = True) -> None:
        from movement_primitives.dmp import DMP as _DMP

        mean = sample_mean(demos)
        t = np.arange(len(mean)) * dt
        self.dt, self.horizon, self.p = float(dt), len(mean) - 1, mean.shape[1]
        self.dmp = _DMP(self.p, execution_time=float(t[-1]), dt=dt, n_weights_per_dim=int(n_weights),
                        smooth_scaling=smooth_scaling)
        self.dmp.imitate(t, mean)
        self.goal = np.array(self.dmp.goal_y, dtype=np.float64)

    def rollout(self, x0: np.ndarray, n_steps: int, perturb: Pushes = None,
                goal: np.ndarray | None = None) -> np.ndarray:
        x0 = _starts(x0, self.p)
        pushes = _push_table(perturb, n_steps, x0.shape)
        goal = self.goal if goal is None else np.asarray(goal, dtype=np.float64)
        out = np.empty((len(x0), n_steps + 1, self.p))
        dmp = self.dmp
        # The library steps one trajectory at a time (its state lives in the object).
        for b, start in enumerate(x0):
            dmp.configure(start_y=start.copy(), start_yd=np.zeros(self.p), goal_y=goal.copy())
            dmp.reset()
            dmp.initialized = True  # else its first step would undo a push at step 0
            for t in range(n_steps + 1):
                # A push moves the system's state: the library's integrator carries it on.
                dmp.current_y += pushes[t, b]
                out[b, t] = dmp.current_y
                if t < n_steps:
                    dmp.step(dmp.current_y, dmp.current_yd)
        return out


class LibraryProMP:
    """movement_primitives' ``ProMP`` (``n_weights`` per dimension) over normalised time."""

    def __init__(self, demos: Sequence[np.ndarray], dt: float, n_weights: int = 30, ridge: float = 1e-6) -> None:
        from movement_primitives.promp import ProMP

        pos = positions(demos)
        self.p = pos[0].shape[1]
        self.promp = ProMP(self.p, n_weights_per_dim=int(n_weights))
        # Per-demonstration weights (the library's ridge regression) and their Gaussian; the
        # library's EM (ProMP.imitate) gives the same kind of distribution at 1-5 s per shape.
        w = np.array([self.promp.weights(np.linspace(0.0, 1.0, len(d)), d) for d in pos])
        cov = np.cov(w.T) if len(w) > 1 else np.zeros((w.shape[1],) * 2)
        # A small isotropic floor keeps every direction conditionable (the demonstrations span
        # at most M - 1 of them), as a prior on the weights would.
        cov += ridge * max(float(np.trace(cov)) / len(cov), 1e-12) * np.eye(len(cov))
        self.promp.from_weight_distribution(w.mean(0), cov)
        self.horizon = int(round(np.mean([len(d) for d in pos]))) - 1
        self.grid = np.linspace(0.0, 1.0, self.horizon + 1)

    def _mean(self, promp) -> np.ndarray:
        return promp.mean_trajectory(self.grid.copy())  # (the library scales its argument in place)

    def rollout(self, x0: np.ndarray, n_steps: int, perturb: Pushes = None,
                goal: np.ndarray | None = None) -> np.ndarray:
        x0 = _starts(x0, self.p)
        pushes = _push_table(perturb, n_steps, x0.shape)
        index = np.minimum(np.arange(n_steps + 1), self.horizon)   # holds its end after its duration
        out = np.empty((len(x0), n_steps + 1, self.p))
        for b, start in enumerate(x0):
            promp = self.promp.condition_position(start, t=0.0)
            if goal is not None:
                promp = promp.condition_position(np.asarray(goal, dtype=np.float64), t=1.0)
            path = self._mean(promp)[index]
            for t in np.flatnonzero(np.any(pushes[:, b] != 0, axis=1)):
                # Pushed: condition on where it is now and follow the new mean from here.
                here = path[t] + pushes[t, b]
                promp = promp.condition_position(here, t=float(self.grid[index[t]]))
                path[t:] = self._mean(promp)[index[t:]]
                path[t] = here
            out[b] = path
        return out


#: The methods in the bench's column order.
METHODS = ("ours", "paper", "mp DMP", "mp ProMP", "our DMP")
#: The reference every ratio is taken against.
REFERENCE = "mp DMP"


def build_peers(demos: Sequence[np.ndarray], dt: float, model: HMM, *, n_weights: int = 30) -> dict:
    """Every method of :data:`METHODS`, fitted on the same demonstrations (``model`` is the HMM
    both of our forms share)."""
    from teach_app.model import PAPER

    return {"ours": Ours(model, dt), "paper": Ours(model, dt, **PAPER),
            "mp DMP": LibraryDMP(demos, dt, n_weights), "mp ProMP": LibraryProMP(demos, dt, n_weights),
            "our DMP": OwnDMP(demos, dt, model.n_states)}
