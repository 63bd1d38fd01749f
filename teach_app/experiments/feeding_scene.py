"""The feeding scene of the second experiment and its scripted demonstrations.

HOAP-3 takes food from a plate with the spoon in its right hand and brings it to Robota's
mouth (the ``plate`` and ``mouth`` landmarks of robots/hoap3/rig.toml). Between
demonstrations the teacher moves the plate on its table and Robota on the floor: a
:class:`Layout` is a planar offset (x, y in metres, yaw in radians) of each landmark from its
default pose (the plate stays on its table, the mouth at Robota's height).

A feeding motion (:func:`feeding_path`) goes through waypoints given in the frame of the
landmark they belong to: above the plate, down into it, a scoop along its surface (towards HOAP-3: the far side of the plate is
beyond the 4-DOF arm's reach with the spoon raised), then up to
the front of the mouth and into it. The first half is therefore consistent in the plate's
frame, the second in the mouth's: what the two per-landmark HMMs must discover. Timing is a
clamped cubic spline through the waypoints (at rest at both ends). No layout is published:
these numbers are our estimates, checked reachable by the IK.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from teach_app.experiments.teacher import ScriptedTeacher
from teach_app.robot import Rig, load_rig
from teach_app.poses import matrix_to_pose
from teach_app.session import Session

EFFECTOR = "spoon"
LANDMARKS = ("plate", "mouth")

#: Waypoints: (phase in [0, 1], landmark, (3,) position in that landmark's frame, metres).
#: The mouth frame's x axis points out of Robota's face, towards HOAP-3.
WAYPOINTS = (
    (0.00, "plate", (0.04, 0.0, 0.07)),
    (0.22, "plate", (0.015, 0.0, 0.008)),
    (0.36, "plate", (-0.015, 0.0, 0.003)),
    (0.80, "mouth", (0.07, 0.0, -0.015)),
    (1.00, "mouth", (0.0, 0.0, 0.0)),
)
#: Nominal duration of a feeding motion, seconds (a slow, careful drag).
DURATION = 3.0


@dataclass(frozen=True)
class Layout:
    """Landmark offsets from their default poses: name -> (dx, dy, dyaw) (m, m, rad)."""

    offsets: dict[str, tuple[float, float, float]]

    def poses(self, rig: Rig) -> dict[str, np.ndarray]:
        """Landmark name -> ``(4, 4)`` world pose: the default turned by dyaw about its own z
        axis and moved by (dx, dy) in the world."""
        out = {}
        for name in LANDMARKS:
            dx, dy, yaw = self.offsets.get(name, (0.0, 0.0, 0.0))
            c, s = np.cos(yaw), np.sin(yaw)
            turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            pose = rig.landmarks[name].pose.copy()
            pose[:3, :3] = pose[:3, :3] @ turn
            pose[:2, 3] += (dx, dy)
            out[name] = pose
        return out

    def scaled(self, factor: float) -> Layout:
        return Layout({k: tuple(float(factor * v) for v in off) for k, off in self.offsets.items()})


#: The four demonstrations' layouts: the plate moved by up to 3 cm and 11 degrees, Robota by
#: up to 3 cm and 11 degrees, combined so that each landmark's pose seen from the other one
#: varies as much as possible (at least 5 cm, one standard deviation, in every horizontal
#: direction; found by a search over the corners of the two ranges). Otherwise a frame learns
#: a consistency that only the demonstrations' choice of layouts made, e.g. the mouth always
#: 2 cm in front of the plate, and insists on it for new layouts. Robota only moves away from
#: HOAP-3 (x >= 0): closer, the 4-DOF arm cannot bring the spoon in front of a turned mouth.
DEMO_LAYOUTS = (
    Layout({"plate": (-0.03, 0.03, 0.2), "mouth": (0.0, -0.03, -0.15)}),
    Layout({"plate": (0.03, -0.03, -0.2), "mouth": (0.0, 0.03, -0.15)}),
    Layout({"plate": (0.03, 0.0, -0.2), "mouth": (0.0, -0.03, 0.0)}),
    Layout({"plate": (-0.03, -0.03, 0.2), "mouth": (0.03, 0.03, 0.2)}),
)


def demonstrated_range() -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` ``(2, 3)`` per landmark (plate, mouth) of the demonstrations' offsets."""
    arr = np.array([[layout.offsets[n] for n in LANDMARKS] for layout in DEMO_LAYOUTS])
    return arr.min(0), arr.max(0)


def random_layout(rng: np.random.Generator, scale: float = 1.0) -> Layout:
    """A layout drawn uniformly from the demonstrated range, or from it ``scale`` times larger
    (about its centre) with at least one offset beyond the range when ``scale > 1``."""
    lo, hi = demonstrated_range()
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    u = rng.uniform(-1.0, 1.0, lo.shape)
    if scale > 1.0:  # push the largest coordinate to the edge of the larger box
        i = np.unravel_index(np.argmax(np.abs(u)), u.shape)
        u[i] = np.sign(u[i]) or 1.0
    off = centre + scale * half * u
    return Layout({name: tuple(float(v) for v in off[k]) for k, name in enumerate(LANDMARKS)})


@dataclass(frozen=True)
class FeedingStyle:
    """One demonstration's departures: speed factor, lift factor (how high the spoon goes above
    the plate), waypoint jitter (6, 3) metres."""

    speed: float = 1.0
    lift: float = 1.0
    jitter: tuple = ()

    @classmethod
    def draw(cls, rng: np.random.Generator) -> FeedingStyle:
        """Speed +/- 8 %, lift +/- 10 %, waypoints +/- 3 mm (one standard deviation)."""
        jitter = rng.normal(0.0, 0.003, (len(WAYPOINTS), 3))
        jitter[[2, -1]] *= 0.5  # the scoop and the mouth are aimed at with care
        return cls(float(np.exp(rng.normal(0.0, 0.08))), float(1.0 + rng.normal(0.0, 0.1)),
                   tuple(map(tuple, jitter)))


def waypoint_positions(landmarks: dict[str, np.ndarray], style: FeedingStyle = FeedingStyle(),
                       start=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Phases ``(W,)`` and world positions ``(W, 3)`` of the waypoints for these landmark poses;
    ``start`` moves the first waypoint (plate frame, m)."""
    phases, points = [], []
    for i, (phase, name, local) in enumerate(WAYPOINTS):
        local = np.array(local, dtype=np.float64)
        if name == "plate" and local[2] > 0.02:
            local[2] *= style.lift
        if style.jitter:
            local = local + np.array(style.jitter[i])
        if i == 0:
            local = local + np.asarray(start)
        pose = landmarks[name]
        phases.append(phase)
        points.append(pose[:3, :3] @ local + pose[:3, 3])
    return np.array(phases), np.array(points)


def feeding_path(landmarks: dict[str, np.ndarray], style: FeedingStyle = FeedingStyle(), start=(0.0, 0.0, 0.0)):
    """``path(u)`` -> ``(N, 3)`` world spoon targets for ``u`` in [0, 1] (the teacher's input)."""
    phases, points = waypoint_positions(landmarks, style, start)
    spline = CubicSpline(phases, points, axis=0, bc_type="clamped")
    return lambda u: spline(np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0))


def build_session(n_demonstrations: int = 4, *, seed: int = 11, dt: float = 0.01) -> Session:
    """The feeding session: one demonstration per layout of :data:`DEMO_LAYOUTS` (the first
    ``n_demonstrations``), each recorded with its landmark poses."""
    if not 1 <= n_demonstrations <= len(DEMO_LAYOUTS):
        raise ValueError(f"n_demonstrations must be 1 to {len(DEMO_LAYOUTS)}, got {n_demonstrations}")
    rig = load_rig("hoap3")
    rng = np.random.default_rng(seed)
    teacher = ScriptedTeacher(rig, EFFECTOR, seed=seed + 1, dt=dt)
    session = Session.new("hoap3")
    for i, layout in enumerate(DEMO_LAYOUTS[:n_demonstrations]):
        landmarks = layout.poses(rig)
        style = FeedingStyle.draw(rng)
        path = feeding_path(landmarks, style, rng.normal(0.0, 0.008, 3))
        teacher.move_to(path(np.zeros(1))[0])
        recording = teacher.demonstrate(path, DURATION * style.speed)
        session.add_demonstration(recording.t, recording.poses, recording.joints,
                                  {n: matrix_to_pose(p) for n, p in landmarks.items()},
                                  name=f"feeding {i + 1}", source="script")
    for name, pose in Layout({}).poses(rig).items():  # the scene opens on the default layout
        session.set_landmark(name, matrix_to_pose(pose))
    return session
