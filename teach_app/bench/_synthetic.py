"""Generated demonstrations with known structure, for tests and benchmarks.

All in metres and seconds, sampled at ``dt``; every demonstration starts and ends at rest
(minimum-jerk timing), and is returned as ``(T, 2P)`` rows ``[x, dx]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teach_app.model.frames import TaskFrame

DT = 0.01


def min_jerk(n: int) -> np.ndarray:
    """Minimum-jerk timing ``s (n,)`` from 0 to 1 with zero velocity and acceleration at both ends."""
    u = np.linspace(0.0, 1.0, n)
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def through(points: np.ndarray, n: int) -> np.ndarray:
    """A smooth path ``(n, P)`` from ``points[0]`` through ``points[1]`` (at half time) to
    ``points[2]``: a quadratic Bezier timed by :func:`min_jerk`."""
    a, v, c = points
    s = min_jerk(n)[:, None]
    ctrl = 2 * v - 0.5 * (a + c)  # the control point that puts the curve on v at s = 1/2
    return (1 - s) ** 2 * a + 2 * s * (1 - s) * ctrl + s**2 * c


def with_velocity(x: np.ndarray, dt: float = DT) -> np.ndarray:
    return np.hstack([x, np.gradient(x, dt, axis=0)])


def reaching(n_demos: int = 4, *, seed: int = 0, n: int = 200) -> list[np.ndarray]:
    """Curved reaches from around (0.4, 0.3) to (0, 0) in the plane, ``(n, 4)`` each."""
    rng = np.random.default_rng(seed)
    demos = []
    for _ in range(n_demos):
        start = np.array([0.4, 0.3]) + rng.normal(0, 0.02, 2)
        via = np.array([0.25, -0.05]) + rng.normal(0, 0.01, 2)
        m = n + int(rng.integers(-20, 20))
        demos.append(with_velocity(through(np.stack([start, via, np.zeros(2)]), m)))
    return demos


@dataclass
class Alternatives:
    """Two motion variants from two start regions to one goal, unlabeled once mixed."""

    demos: list[np.ndarray]
    labels: list[int]
    starts: np.ndarray      # (2, P) centres of the start regions
    vias: np.ndarray        # (2, P) via point of each variant
    goal: np.ndarray        # (P,)


def alternatives(n_per_variant: int = 4, *, seed: int = 0, n: int = 200) -> Alternatives:
    """Variant 0 goes up through (0.3, 0.45), variant 1 down through (0.3, -0.45); they start
    around (0, +/-0.25) and both end at (0.6, 0), in random order."""
    rng = np.random.default_rng(seed)
    starts = np.array([[0.0, 0.25], [0.0, -0.25]])
    vias = np.array([[0.3, 0.45], [0.3, -0.45]])
    goal = np.array([0.6, 0.0])
    demos, labels = [], []
    for label in rng.permutation(np.repeat([0, 1], n_per_variant)):
        start = starts[label] + rng.normal(0, 0.015, 2)
        via = vias[label] + rng.normal(0, 0.008, 2)
        m = n + int(rng.integers(-15, 15))
        demos.append(with_velocity(through(np.stack([start, via, goal + rng.normal(0, 0.003, 2)]), m)))
        labels.append(int(label))
    return Alternatives(demos, labels, starts, vias, goal)


def rotation_2d(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


@dataclass
class TwoLandmarks:
    """Pass landmark A (at mid-motion), then end on B, with the landmarks moved between
    demonstrations. ``poses[m] = {"A": (origin, R), "B": (origin, R)}``; ``world[m]`` are the
    demonstrations in the world, ``(T, 4)``."""

    world: list[np.ndarray]
    poses: list[dict[str, tuple[np.ndarray, np.ndarray]]]

    def in_frame(self, name: str) -> list[np.ndarray]:
        """The demonstrations seen from landmark ``name``'s frame, ``(T, 4)`` rows ``[x, dx]``
        each (the data that frame's model learns from)."""
        return [np.hstack(TaskFrame(*pose[name]).to_local(w[:, :2], w[:, 2:]))
                for w, pose in zip(self.world, self.poses)]


def landmark_layout(rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A random layout inside the demonstrated range: A around (0.3, 0.2), B around (0.6, -0.1)."""
    a = np.array([0.3, 0.2]) + rng.uniform(-0.08, 0.08, 2)
    b = np.array([0.6, -0.1]) + rng.uniform(-0.08, 0.08, 2)
    return {"A": (a, rotation_2d(rng.uniform(-0.5, 0.5))), "B": (b, rotation_2d(rng.uniform(-0.5, 0.5)))}


def two_landmarks(n_demos: int = 6, *, seed: int = 0, n: int = 200) -> TwoLandmarks:
    rng = np.random.default_rng(seed)
    world, poses = [], []
    for _ in range(n_demos):
        layout = landmark_layout(rng)
        (oa, ra), (ob, rb) = layout["A"], layout["B"]
        start = np.array([0.0, 0.0]) + rng.normal(0, 0.02, 2)
        # One smooth motion that passes through A (without stopping) at half time and ends on B.
        world.append(with_velocity(through(np.stack([start, oa, ob]), n + int(rng.integers(-15, 15)))))
        poses.append(layout)
    return TwoLandmarks(world, poses)
