"""Never run away: a reproduction stays inside the region the demonstrations cover.

A :class:`Region` is an axis-aligned box in the world's position coordinates: the
demonstrations' bounding box (and where the landmarks are now: a task defined by the
landmarks lies around them) grown by a stated margin, optionally cut to the robot's reach by
the caller. :func:`guard` checks a finished rollout: at the first step that would leave the
region the hand stops (it holds its last position inside, at rest, for the remaining steps),
and the rollout says why. "Leaving" is moving further out: a hand pushed outside (or started
there) that comes back is let be, and the push itself is no step of the motion's own; a rollout that ends away from its goal says how far. The dynamics
are causal, so stopping a computed rollout at a step is the same as stopping it while it runs.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

#: Default margin (m) by which the region grows beyond the demonstrations and the landmarks.
MARGIN = 0.05
#: A rollout ending further than this (m) from its goal says so (the issue's 2 cm target).
GOAL_TOLERANCE = 0.02
#: Speed (m/s) below which a rollout's end counts as at rest.
REST_SPEED = 0.005


@dataclass(frozen=True)
class Region:
    """The box ``lo (P,) <= x <= hi (P,)`` and the ``margin`` it was grown by."""

    lo: np.ndarray
    hi: np.ndarray
    margin: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (self.lo, self.hi))
        if lo.shape != hi.shape or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)) or np.any(lo > hi):
            raise ValueError("a region needs finite lo <= hi of the same length (the position coordinates)")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def around(cls, positions: Iterable[np.ndarray], margin: float = MARGIN,
               points: Sequence[np.ndarray] = ()) -> Region:
        """The bounding box of ``positions`` (``(T, P)`` arrays, e.g. the demonstrations in the
        world) and of ``points`` (e.g. the landmarks' current origins), grown by ``margin``."""
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        stacked = [np.atleast_2d(np.asarray(p, dtype=np.float64)) for p in positions]
        stacked += [np.atleast_2d(np.asarray(p, dtype=np.float64)) for p in points]
        if not stacked:
            raise ValueError("a region needs at least one demonstration")
        allx = np.concatenate(stacked)
        return cls(allx.min(0) - margin, allx.max(0) + margin, float(margin))

    def intersection(self, lo: np.ndarray, hi: np.ndarray) -> Region:
        """This region cut to the box ``lo``, ``hi`` (e.g. the robot's reach); a ``ValueError``
        when they do not overlap."""
        lo, hi = np.maximum(self.lo, lo), np.minimum(self.hi, hi)
        if np.any(lo > hi):
            raise ValueError("the region the demonstrations cover lies outside the given box (the robot's reach?)")
        return Region(lo, hi, self.margin)

    def contains(self, x: np.ndarray) -> np.ndarray:
        """``(...)`` whether each position ``x (..., P)`` lies inside."""
        x = np.asarray(x)
        return np.all((x >= self.lo) & (x <= self.hi), axis=-1)

    def outside_by(self, x: np.ndarray) -> np.ndarray:
        """``(...)`` how far each position lies outside the box (0 inside)."""
        x = np.asarray(x)
        return np.linalg.norm(np.maximum(self.lo - x, 0.0) + np.maximum(x - self.hi, 0.0), axis=-1)


@dataclass
class Verdict:
    """What :func:`guard` found for one start: ``stop_step`` (the step the hand stopped at, or
    None) and ``message`` (a sentence for the user, or None when all is well)."""

    stop_step: int | None = None
    message: str | None = None


def leaving_step(x: np.ndarray, region: Region, pushed: Iterable[int] = ()) -> int | None:
    """The first step of ``x (n+1, P)`` that lies outside ``region`` and further out than the
    step before, the steps ``pushed`` (a displacement from outside the motion) left out; None
    when there is none."""
    far = region.outside_by(x)
    out = np.zeros(len(x), dtype=bool)
    out[1:] = (far[1:] > 0.0) & (far[1:] > far[:-1] + 1e-12)
    out[[k for k in pushed if 0 < k < len(x)]] = False
    return int(np.argmax(out)) if out.any() else None


def guard(x: np.ndarray, dx: np.ndarray, region: Region | None, goal: np.ndarray | None = None,
          tolerance: float = GOAL_TOLERANCE, note: str | None = None,
          pushed: Iterable[int] = ()) -> tuple[np.ndarray, np.ndarray, Verdict]:
    """One rollout ``x``, ``dx (n+1, P)`` checked against ``region`` and ``goal (P,)``.

    Returns the positions and velocities as they are after the stop (unchanged when it never
    leaves the region) and the :class:`Verdict`. A goal outside the region stops the hand at
    its start; a rollout ending further than ``tolerance`` from the goal, or not at rest,
    says so without stopping; otherwise ``note`` (e.g. frames that disagree about the goal)
    is the message. ``pushed``: the steps a push displaced the hand at (:func:`leaving_step`)."""
    if region is not None and goal is not None and not region.contains(goal):
        x, dx = np.repeat(x[:1], len(x), 0), np.zeros_like(dx)
        return x, dx, Verdict(0, f"the goal lies {_length(region.outside_by(goal))} outside the region the "
                                 f"demonstrations cover (grown by {_length(region.margin)}): not moving; place "
                                 "the landmarks closer to where they were during the demonstrations")
    t = None if region is None else leaving_step(x, region, pushed)
    if t is not None:
        stop = max(t - 1, 0)
        x, dx = x.copy(), dx.copy()
        x[stop:] = x[stop]
        dx[stop:] = 0.0
        where = "" if goal is None else f" ({_length(np.linalg.norm(x[stop] - goal))} from the goal)"
        return x, dx, Verdict(stop, f"stopped at step {stop}{where}: the motion would leave the region the "
                                    f"demonstrations cover (grown by {_length(region.margin)}); the landmarks or "
                                    "the start are too far from where they were demonstrated, or this controller "
                                    "does not hold the model there")
    if goal is not None:
        miss = float(np.linalg.norm(x[-1] - goal))
        if miss > tolerance:
            return x, dx, Verdict(None, f"ended {_length(miss)} from the goal (more than {_length(tolerance)}): "
                                        "the model cannot bring the hand there for this layout")
    if np.linalg.norm(dx[-1]) > REST_SPEED:
        return x, dx, Verdict(None, f"still moving at {np.linalg.norm(dx[-1]):.3f} m/s at the last step: "
                                    "reproduce for longer")
    return x, dx, Verdict(None, note)


def guard_rollout(x: np.ndarray, dx: np.ndarray, region: Region | None, goal: np.ndarray | None = None,
                  note: str | None = None, pushed: Iterable[int] = ()
                  ) -> tuple[np.ndarray, np.ndarray, int | None | list, str | None | list]:
    """:func:`guard` of one rollout ``(n+1, P)`` or of each of a batch ``(B, n+1, P)``:
    ``(x, dx, stop_step, message)``, the last two one per start with a batch."""
    pushed = list(pushed)
    if x.ndim == 2:
        x, dx, verdict = guard(x, dx, region, goal, note=note, pushed=pushed)
        return x, dx, verdict.stop_step, verdict.message
    checked = [guard(xb, dxb, region, goal, note=note, pushed=pushed) for xb, dxb in zip(x, dx)]
    return (np.stack([c[0] for c in checked]), np.stack([c[1] for c in checked]),
            [c[2].stop_step for c in checked], [c[2].message for c in checked])


def _length(metres: float) -> str:
    return f"{100 * float(metres):.1f} cm"
