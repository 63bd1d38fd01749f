"""A reproduction that arrives and stops: roll out until the motion rests at the learned end.

A reproduction has no fixed length: it ends when the motion has come to rest at the end the
model learned -- its speed below a small share of the model's speed for a short hold, with
the forward variable on the states where the demonstrations ended (``HMM.finals``) -- or, if
it never does, at a bound, with a message saying so. Resting anywhere else (a stall on the
way) is not arriving: the rollout goes on, and may still move on.

The rollout is computed in one call and cut at the first sample of the hold, so the result
equals :meth:`Reproducer.rollout` up to that step. Where the reproducer allows it
(``Reproducer.can_stop``: start points ``(B, P)``, no region), the rollout ends as soon as every
one of them has come to rest, instead of running on to the bound.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from teach_app.model.control import Reproducer, Rollout

#: The motion rests when its speed stays below this share of the model's peak state speed...
REST_FRACTION = 0.02
#: ... for this long, seconds.
REST_HOLD = 0.1
#: The forward variable must hold at least this much on the states where demonstrations end.
END_WEIGHT = 0.5
#: A state is one where demonstrations end when it holds at least this share of ``finals``'s largest.
FINAL_SHARE = 0.05


@dataclass
class Arrival:
    """A reproduction until rest: ``rollout`` (cut at the first step of the rest; the whole
    rollout when it never came to rest), ``at_rest`` whether it came to rest at the learned
    end, ``n_steps`` the steps it took, and ``message`` a sentence for the user."""

    rollout: Rollout
    at_rest: bool
    n_steps: int
    message: str


def rest_speed(reproducer: Reproducer, fraction: float = REST_FRACTION) -> float:
    """The speed below which a reproduction rests: ``fraction`` of the largest state mean
    speed of the (first) model, in its units per second."""
    model = next(iter(reproducer.models.values()))
    return fraction * float(np.linalg.norm(model.means[:, reproducer.vel_dims], axis=1).max())


def end_states(reproducer: Reproducer) -> np.ndarray:
    """``(K,)`` bool: the (first) model's states where demonstrations ended (``HMM.finals``;
    without them, the stickiest state)."""
    model = next(iter(reproducer.models.values()))
    finals = getattr(model, "finals", None)
    if finals is None or not np.max(finals) > 0:
        stay = np.diag(model.trans)
        return stay >= stay.max() - 1e-12
    return np.asarray(finals) >= FINAL_SHARE * np.max(finals)


def rest_steps(dx: np.ndarray, h: np.ndarray, speed: float, ends: np.ndarray, hold: int) -> np.ndarray:
    """Per rollout, the first step of a rest at the end, or -1: ``dx (B, T, P)``, ``h (B, T, K)``.

    A rest is ``hold`` consecutive steps slower than ``speed`` with at least :data:`END_WEIGHT`
    of the forward variable on the ``ends`` states.
    """
    still = (np.linalg.norm(dx, axis=2) < speed) & (h[:, :, ends].sum(2) >= END_WEIGHT)
    if still.shape[1] < hold:
        return np.full(len(still), -1)
    rests = np.lib.stride_tricks.sliding_window_view(still, hold, axis=1).all(-1)  # (B, T - hold + 1)
    return np.where(rests.any(1), rests.argmax(1), -1)


class _RestWatch:
    """Where each rollout first came to rest (``first``, -1: not yet), found a part at a time:
    each call looks at the steps since the last one (and the ``hold - 1`` before them), and
    says whether every rollout has come to rest (a rollout's ``stop``). Rests that begin
    before ``min_steps`` do not count."""

    def __init__(self, n: int, speed: float, ends: np.ndarray, hold: int, min_steps: int) -> None:
        self.speed, self.ends, self.hold, self.min_steps = speed, ends, hold, min_steps
        self.first = np.full(n, -1)
        self.checked = 0  # steps looked at so far

    def __call__(self, t: int, dx: np.ndarray, h: np.ndarray) -> bool:
        low = max(self.checked - self.hold + 1, 0)
        moving = dx[low:t + 1].transpose(1, 0, 2).copy()  # (B, n, P)
        moving[:, :max(self.min_steps - low, 0)] = np.inf
        found = rest_steps(moving, h[low:t + 1].transpose(1, 0, 2), self.speed, self.ends, self.hold)
        new = (self.first < 0) & (found >= 0)
        self.first[new] = found[new] + low
        self.checked = t + 1
        return bool(np.all(self.first >= 0))


def reproduce_until_rest(reproducer: Reproducer, x0: np.ndarray, max_steps: int, *,
                         dx0: np.ndarray | None = None, perturb: Mapping[int, np.ndarray] | None = None,
                         min_steps: int = 0, fraction: float = REST_FRACTION,
                         hold: float = REST_HOLD) -> Arrival | list[Arrival]:
    """Reproduce from ``x0 (P,)`` until the motion rests at the learned end, at most
    ``max_steps`` steps; ``(B, P)`` start points give one :class:`Arrival` each.

    A rest that begins before ``min_steps`` does not end it (e.g. after a push at that step,
    the motion must rest again). ``dx0``, ``perturb`` as in :meth:`Reproducer.rollout`.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    single = x0.ndim == 1
    n_hold = max(int(round(hold / reproducer.dt)), 1)
    speed, ends = rest_speed(reproducer, fraction), end_states(reproducer)
    # Only rests from min_steps on count (the watch masks earlier steps as moving).
    watch = _RestWatch(1 if single else len(x0), speed, ends, n_hold, min_steps)
    early = {} if single or not reproducer.can_stop else {"stop": watch}
    out = reproducer.rollout(x0, max_steps, dx0=dx0, perturb=perturb, **early)
    dx, h = (out.dx[None], out.h[None]) if single else (out.dx, out.h)
    watch(dx.shape[1] - 1, dx.transpose(1, 0, 2), h.transpose(1, 0, 2))  # the steps it has not seen
    first = watch.first
    arrivals = []
    for b, f in enumerate(first):
        x, v, hh, kp = (out.x, out.dx, out.h, out.kp) if single else (out.x[b], out.dx[b], out.h[b], out.kp[b])
        # The guard's verdict (a region, a TP-HMM's goal) stays with the cut rollout.
        stop, said = (out.stop_step, out.message) if single else (
            out.stop_step[b] if out.stop_step is not None else None, out.message[b] if out.message is not None else None)
        if f >= 0:
            n = int(f)
            message = f"came to rest at the learned end after {n * reproducer.dt:.2f} s"
        elif stop is not None:  # held where the guard stopped it: no idle standing to the bound
            n = min(int(stop) + n_hold, int(max_steps))
            message = (f"stopped after {int(stop) * reproducer.dt:.2f} s, before it came to rest at the "
                       "learned end")
        else:
            n = int(max_steps)
            message = (f"never came to rest at the learned end: stopped at the bound of {n * reproducer.dt:.2f} s "
                       f"(still moving at {np.linalg.norm(v[-1]):.3g} units/s)")
        arrivals.append(Arrival(Rollout(x[:n + 1], v[:n + 1], hh[:n + 1], kp[:n + 1], stop, said), f >= 0, n, message))
    return arrivals[0] if single else arrivals
