"""Generated landmark tasks for ``teach-app bench landmarks``: several scenes, layouts inside
and beyond the demonstrated range.

A :class:`Scene` is a motion through waypoints given in the frames of the landmarks they
belong to (or in the world for the start), timed by a clamped cubic spline (at rest at both
ends). A via landmark is approached and left along its own x axis (waypoints before and after
it on that axis), so the approach direction is fixed in its frame; the end landmark is
approached along its x axis too. Between demonstrations every landmark moves by a planar
offset and turns about the vertical (2-D: the plane's normal) within the scene's range.
Units: metres, seconds, radians; dt = 0.01 s. Demonstrations are ``(T, 2P)`` rows
``[x, dx]`` in the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from teach_app.model.frames import TaskFrame

DT = 0.01
#: Nominal duration of a demonstration (s): the issue's 3 s.
DURATION = 3.0


def rotation_about_z(angle: float, dim: int) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    r = np.array([[c, -s], [s, c]])
    if dim == 2:
        return r
    out = np.eye(3)
    out[:2, :2] = r
    return out


@dataclass(frozen=True)
class Scene:
    """A task: ``landmarks`` name -> nominal ``(origin (P,), yaw)``; ``waypoints``: (phase,
    landmark name or "" for the world, local position (P,)); ``vias``: the landmarks passed,
    ``end``: the landmark the motion ends on; ``offset``/``yaw``: the demonstrations' range
    (+/- metres per horizontal axis, +/- radians)."""

    name: str
    landmarks: dict
    waypoints: tuple
    vias: tuple
    end: str
    offset: float = 0.05
    yaw: float = np.radians(15.0)
    #: One standard deviation of the jitter of every waypoint (m) and of the start (m).
    jitter: float = 0.003
    start_jitter: float = 0.015

    @property
    def dim(self) -> int:
        return len(next(iter(self.landmarks.values()))[0])

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.landmarks)

    def layout(self, offsets: np.ndarray) -> dict[str, TaskFrame]:
        """Landmark poses for ``offsets (L, 3)``: per landmark (dx, dy, dyaw) from its nominal pose."""
        out = {}
        for (name, (origin, yaw)), (dx, dy, dyaw) in zip(self.landmarks.items(), offsets):
            o = np.array(origin, dtype=np.float64)
            o[:2] += (dx, dy)
            out[name] = TaskFrame(o, rotation_about_z(yaw + dyaw, self.dim))
        return out

    def demo_offsets(self, rng: np.random.Generator) -> np.ndarray:
        """One demonstration's ``(L, 3)`` offsets, uniform in the scene's range."""
        half = np.array([self.offset, self.offset, self.yaw])
        return rng.uniform(-1.0, 1.0, (len(self.landmarks), 3)) * half

    def path(self, frames: dict[str, TaskFrame], rng: np.random.Generator | None, n: int) -> np.ndarray:
        """``(n, P)`` world positions of one motion for landmarks at ``frames`` (with waypoint
        and start jitter drawn from ``rng`` when given)."""
        phases, points = [], []
        for i, (phase, name, local) in enumerate(self.waypoints):
            local = np.array(local, dtype=np.float64)
            if rng is not None:
                local = local + rng.normal(0.0, self.start_jitter if i == 0 else self.jitter, len(local))
            points.append(local if not name else frames[name].to_world(local))
            phases.append(phase)
        spline = CubicSpline(phases, np.array(points), axis=0, bc_type="clamped")
        return spline(np.linspace(0.0, 1.0, n))


def with_velocity(x: np.ndarray, dt: float = DT) -> np.ndarray:
    return np.hstack([x, np.gradient(x, dt, axis=0)])


@dataclass
class Demonstrations:
    """``world[m] (T_m, 2P)`` with landmark poses ``poses[m]`` and their ``offsets[m] (L, 3)``."""

    scene: Scene
    world: list
    poses: list
    offsets: np.ndarray

    def range(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` ``(L, 3)``: the demonstrated range of every landmark's offsets."""
        return self.offsets.min(0), self.offsets.max(0)


def demonstrate(scene: Scene, n_demos: int, seed: int) -> Demonstrations:
    """``n_demos`` demonstrations of ``scene``: speeds +/- 8 % and jitter per demonstration."""
    rng = np.random.default_rng(seed)
    world, poses, offsets = [], [], []
    for _ in range(n_demos):
        off = scene.demo_offsets(rng)
        frames = scene.layout(off)
        n = int(round(DURATION * np.exp(rng.normal(0.0, 0.08)) / DT))
        world.append(with_velocity(scene.path(frames, rng, n)))
        poses.append(frames)
        offsets.append(off)
    return Demonstrations(scene, world, poses, np.array(offsets))


def layout_offsets(demos: Demonstrations, scale: float, rng: np.random.Generator) -> np.ndarray:
    """A layout's ``(L, 3)`` offsets drawn uniformly from the demonstrated range (``scale`` 1)
    or from it ``scale`` times as large about its centre, with the largest coordinate pushed to
    that box's edge (so that it lies beyond the demonstrated range)."""
    lo, hi = demos.range()
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    u = rng.uniform(-1.0, 1.0, lo.shape)
    if scale > 1.0:
        i = np.unravel_index(np.argmax(np.abs(u)), u.shape)
        u[i] = np.sign(u[i]) or 1.0
    return centre + scale * half * u


#: Two landmarks in the plane: start near the origin, pass V along its x axis, end on E
#: coming along its x axis.
VIA_END = Scene(
    "2-D via + end", {"V": ((0.30, 0.20), 0.0), "E": ((0.60, -0.10), -0.5)},
    ((0.0, "", (0.0, 0.0)), (0.33, "V", (-0.07, 0.0)), (0.45, "V", (0.0, 0.0)), (0.57, "V", (0.07, 0.0)),
     (0.85, "E", (-0.08, 0.0)), (1.0, "E", (0.0, 0.0))),
    ("V",), "E")

#: Three landmarks in the plane: two vias, then the end.
TWO_VIAS_END = Scene(
    "2-D two vias + end", {"V1": ((0.25, 0.20), 0.3), "V2": ((0.50, 0.32), -0.3), "E": ((0.72, 0.0), -1.2)},
    ((0.0, "", (0.0, 0.0)), (0.22, "V1", (-0.06, 0.0)), (0.30, "V1", (0.0, 0.0)), (0.38, "V1", (0.06, 0.0)),
     (0.52, "V2", (-0.06, 0.0)), (0.60, "V2", (0.0, 0.0)), (0.68, "V2", (0.06, 0.0)),
     (0.86, "E", (-0.08, 0.0)), (1.0, "E", (0.0, 0.0))),
    ("V1", "V2"), "E")

#: The feeding task in 3-D (HOAP-3's workspace, teach_app.experiments.feeding_scene's
#: waypoints; the plate's nominal pose and Robota's mouth as in robots/hoap3/rig.toml):
#: above the plate, into it and along it, then up to the front of the mouth and into it. The
#: range is the issue's: both landmarks moved by up to 2.5 cm and turned by up to 20 degrees.
FEEDING_3D = Scene(
    "3-D feeding", {"plate": ((0.22, -0.16, 0.22), 0.0), "mouth": ((0.23, 0.05, 0.28), np.pi)},
    ((0.0, "plate", (0.04, 0.0, 0.07)), (0.22, "plate", (0.015, 0.0, 0.008)), (0.36, "plate", (-0.015, 0.0, 0.003)),
     (0.80, "mouth", (0.07, 0.0, -0.015)), (1.0, "mouth", (0.0, 0.0, 0.0))),
    ("plate",), "mouth", offset=0.025, yaw=np.radians(20.0), start_jitter=0.008)

#: Two landmarks in the plane passed at speed in no particular direction (the generator of
#: ``teach-app bench fidelity``, ``teach_app.bench._synthetic.two_landmarks``, with its wide
#: range of +/- 8 cm and +/- 29 degrees): through A at half time, at rest on B.
PASS_AT_SPEED = Scene(
    "2-D pass A at speed", {"A": ((0.30, 0.20), 0.0), "B": ((0.60, -0.10), 0.0)},
    ((0.0, "", (0.0, 0.0)), (0.5, "A", (0.0, 0.0)), (1.0, "B", (0.0, 0.0))),
    ("A",), "B", offset=0.08, yaw=0.5, start_jitter=0.02)

SCENES = (VIA_END, TWO_VIAS_END, FEEDING_3D, PASS_AT_SPEED)
