"""Person-like drags for ``teach-app bench fidelity``: motion families x kinds of drag.

A person teaches by dragging a gizmo with the mouse. The browser sends the gizmo's pose when
the pointer moves, 20-60 times a second, with jitter; nothing while the pointer stands
still; the server stamps each update on arrival and hears the release. This module makes
such update streams (:class:`Drag`) in metres, from a few motion families, for each kind of
drag a person makes (:data:`DRAG_KINDS`), to be replayed through the real
:class:`~teach_app.recording.DemonstrationRecorder` (:func:`record`), then turned into a
frame's training data as the app does (:func:`frame_arrays`).

Every number is drawn from one seeded generator: the same seed gives the same drags.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from teach_app.poses import pose_relative
from teach_app.recording import DemonstrationRecorder, Recording, estimate_velocity
from teach_app.learning.training_data import mean_orientation, rotation_vectors

#: The kinds of drag a person makes.
DRAG_KINDS = ("released while moving", "smooth stop", "paused halfway", "jittery 30 Hz",
              "held still before release")
#: Steps of the fine grid the true motion is drawn on, seconds.
FINE = 0.001


@dataclass(frozen=True)
class Family:
    """A motion family: ``shape`` ("stroke", "reach", "via", "variants"), in a landmark's frame
    (moved between demonstrations) or the world's, with or without a turning hand."""

    name: str
    shape: str
    landmark: bool = False
    orientation: bool = False
    duration: tuple[float, float] = (0.9, 1.6)


#: The families the bench measures.
FAMILIES = (
    Family("strokes", "stroke"),
    Family("strokes + orientation", "stroke", orientation=True),
    Family("reaching", "reach", duration=(0.8, 1.4)),
    Family("reaching to a landmark", "reach", landmark=True, duration=(0.8, 1.4)),
    Family("via points", "via", duration=(1.4, 2.2)),
    Family("via points + landmark + orientation", "via", landmark=True, orientation=True, duration=(1.4, 2.2)),
    Family("two variants", "variants", duration=(1.0, 1.6)),
    Family("two variants + landmark", "variants", landmark=True, duration=(1.0, 1.6)),
)


@dataclass
class Drag:
    """One drag as the server sees it, and the motion it came from.

    ``t_start`` the drag start (the robot at rest at ``start_pose (7,)``), ``times (N,)`` the
    updates' arrival times and ``poses (N, 7)`` their poses (world, m + unit quaternion),
    ``t_release`` the release. ``end_pose (7,)`` where the hand stopped (noise-free),
    ``landmark (7,)`` the landmark's pose (None: no landmark). ``true_t (M,)``, ``true_x (M, 3)``,
    ``true_v (M, 3)``: the hand's true motion on a 1 ms grid (for measuring estimators).
    """

    kind: str
    variant: int
    t_start: float
    start_pose: np.ndarray
    times: np.ndarray
    poses: np.ndarray
    t_release: float
    end_pose: np.ndarray
    landmark: np.ndarray | None
    true_t: np.ndarray
    true_x: np.ndarray
    true_v: np.ndarray


# -- the shapes, in the task frame (metres) ------------------------------------------------

def _waypoints(shape: str, variant: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` points the hand passes, start first and end last, varied as a person varies."""
    if shape == "stroke":      # a swing: back, through an arc, up and forward
        pts = np.array([[0.0, 0.0, 0.0], [0.14, 0.10, 0.03], [0.30, 0.12, 0.10], [0.45, 0.02, 0.18]])
    elif shape == "reach":     # a reach with a slight arc to a goal
        pts = np.array([[0.0, 0.0, 0.0], [0.13, 0.06, 0.06], [0.30, 0.05, 0.02]])
    elif shape == "via":       # an S through two via points
        pts = np.array([[0.0, 0.0, 0.0], [0.10, 0.12, 0.02], [0.22, -0.06, 0.05], [0.34, 0.08, 0.0],
                        [0.40, 0.02, -0.02]])
    elif shape == "variants":  # two starts and ways, one goal
        side = 1.0 if variant == 0 else -1.0
        pts = np.array([[0.0, 0.16 * side, 0.0], [0.14, 0.22 * side, 0.04], [0.30, 0.08 * side, 0.03],
                        [0.38, 0.0, 0.0]])
    else:
        raise ValueError(f"unknown shape {shape!r}")
    scale = 1.0 + rng.normal(0.0, 0.05)
    pts = pts[-1] + (pts - pts[-1]) * scale  # about the goal: a person aims at it
    n = len(pts)
    # Starts vary most, via points less, the goal least (a person aims at it).
    spread = np.concatenate([[0.012], np.full(n - 2, 0.008), [0.003]])
    pts = pts + rng.normal(0.0, 1.0, pts.shape) * spread[:, None]
    if shape != "variants":  # the whole motion is where it is, except the goal
        pts[:-1] += rng.normal(0.0, 0.004, 3)
    return pts


def _turn(rng: np.random.Generator) -> tuple[Rotation, np.ndarray]:
    """The hand's start orientation and its total turn over the motion (rotation vector, rad)."""
    start = Rotation.from_rotvec(rng.normal(0.0, np.radians(3.0), 3)) * Rotation.from_euler("y", 90, degrees=True)
    total = np.array([0.2, 0.3, 0.9]) + rng.normal(0.0, 0.04, 3)
    return start, total


# -- timing: the phase s(t) of each kind of drag -------------------------------------------

def _min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u ** 2)


def _bell(t: np.ndarray, t0: float, t1: float, s0: float, s1: float, skew: float) -> np.ndarray:
    """A move from phase s0 to s1 between t0 and t1, a bell-shaped speed profile skewed by
    ``skew`` (a person's accelerating and braking phases are not the same length)."""
    u = np.clip((t - t0) / (t1 - t0), 0.0, 1.0) ** skew
    return s0 + (s1 - s0) * _min_jerk(u)


def _phase(kind: str, duration: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """``(t (M,), s (M,), t_release)``: the phase of the path over time on the fine grid, the
    motion starting a moment after the drag starts at t = 0."""
    lead = rng.uniform(0.05, 0.3)
    skew = rng.uniform(0.8, 1.25)
    if kind == "released while moving":
        # A motion planned to end later, cut where it reaches the end at 25-55 % of its peak speed.
        cut = rng.uniform(0.72, 0.85)
        planned = duration / cut
        t = np.arange(0.0, lead + duration + FINE / 2, FINE)
        s = _bell(t, lead, lead + planned, 0.0, 1.0 / _min_jerk(np.array([cut]))[0], 1.0)
        return t, np.minimum(s, 1.0), lead + duration + rng.uniform(0.0, 0.03)
    if kind == "paused halfway":
        half = rng.uniform(0.4, 0.6)
        pause = rng.uniform(0.5, 1.5)
        t1 = lead + duration * half
        t2 = t1 + pause
        t = np.arange(0.0, t2 + duration * (1 - half) + FINE / 2, FINE)
        s = np.where(t < t2, _bell(t, lead, t1, 0.0, half, skew), _bell(t, t2, t[-1], half, 1.0, skew))
        return t, s, t[-1] + rng.uniform(0.02, 0.15)
    hold = rng.uniform(0.5, 2.0) if kind == "held still before release" else rng.uniform(0.0, 0.08)
    t = np.arange(0.0, lead + duration + FINE / 2, FINE)
    return t, _bell(t, lead, lead + duration, 0.0, 1.0, skew), lead + duration + hold


def _update_times(kind: str, t_end: float, moving: np.ndarray, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``(sample times, arrival times)`` of the browser's updates up to ``t_end``: 20-60 Hz
    with jitter (the jittery kind: 30 Hz, +-60 %, up to 40 ms late); none while the pointer
    stands still (``moving`` on the fine grid), unless the hand trembles on the mouse."""
    rate = 30.0 if kind == "jittery 30 Hz" else rng.uniform(20.0, 60.0)
    spread, late = (0.6, 0.04) if kind == "jittery 30 Hz" else (0.25, 0.012)
    n = int(t_end * rate * 2) + 8
    sample = np.cumsum(rng.uniform(1 - spread, 1 + spread, n) / rate)
    sample = sample[sample < t_end]
    if rng.random() < 0.6:  # the pointer still: no update (else a trembling hand keeps sending)
        idx = np.minimum(np.round(sample / FINE).astype(int), len(moving) - 1)
        sample = sample[moving[idx]]
    arrival = np.maximum.accumulate(sample + rng.uniform(0.002, 0.002 + late, len(sample)))
    return sample, arrival


def make_drag(family: Family, kind: str, rng: np.random.Generator, variant: int = 0) -> Drag:
    """One demonstration of ``family`` made with a drag of ``kind``."""
    if kind not in DRAG_KINDS:
        raise ValueError(f"unknown kind of drag {kind!r}; use one of {DRAG_KINDS}")
    pts = _waypoints(family.shape, variant, rng)
    spline = CubicSpline(np.linspace(0.0, 1.0, len(pts)), pts, axis=0, bc_type="clamped")
    duration = rng.uniform(*family.duration)
    t, s, t_release = _phase(kind, duration, rng)
    local = spline(s)
    start_rot, total = _turn(rng)
    rot = Rotation.from_rotvec(s[:, None] * total) * start_rot if family.orientation else \
        Rotation.from_rotvec(np.zeros((len(s), 3))) * start_rot
    if family.landmark:
        origin = np.array([0.5, 0.0, 0.3]) + rng.uniform(-0.07, 0.07, 3)
        frame = Rotation.from_euler("z", rng.uniform(-25.0, 25.0), degrees=True)
    else:
        origin, frame = np.zeros(3), Rotation.identity()
    world = frame.apply(local) + origin
    quat = (frame * rot).as_quat(scalar_first=True)
    vel = np.gradient(world, FINE, axis=0)
    moving = np.linalg.norm(vel, axis=1) > 0.004
    sample, arrival = _update_times(kind, t_release, moving, rng)
    idx = np.minimum(np.round(sample / FINE).astype(int), len(t) - 1)
    noise = rng.uniform(0.5e-3, 1.0e-3) * (2.0 if kind == "jittery 30 Hz" else 1.0)
    pos = world[idx] + rng.normal(0.0, noise, (len(idx), 3))
    wobble = Rotation.from_rotvec(rng.normal(0.0, np.radians(0.3), (len(idx), 3)))
    quats = (wobble * Rotation.from_quat(quat[idx], scalar_first=True)).as_quat(scalar_first=True)
    landmark = np.concatenate([origin, frame.as_quat(scalar_first=True)]) if family.landmark else None
    return Drag(kind, variant, 0.0, np.concatenate([world[0], quat[0]]), arrival, np.hstack([pos, quats]),
                float(max(t_release, arrival[-1] if len(arrival) else 0.0)),
                np.concatenate([world[-1], quat[-1]]), landmark, t, world, vel)


def demonstration_set(family: Family, kinds: list[str], rng: np.random.Generator) -> list[Drag]:
    """Demonstrations of ``family``, one per entry of ``kinds``; the two-variant family
    alternates its variants in random order (unlabelled)."""
    variants = rng.permutation(np.arange(len(kinds)) % 2) if family.shape == "variants" else np.zeros(len(kinds), int)
    return [make_drag(family, kind, rng, int(v)) for kind, v in zip(kinds, variants)]


def record(drag: Drag, **recorder_options) -> Recording:
    """Replay ``drag`` through the app's recorder as the server does: the pose at the drag
    start, every update as it arrives, then the release."""
    recorder = DemonstrationRecorder(**recorder_options)
    recorder.begin_segment()
    recorder.add(drag.t_start, {"hand": drag.start_pose}, {})
    for t, pose in zip(drag.times, drag.poses):
        recorder.add(float(t), {"hand": pose}, {})
    release = getattr(recorder, "release", None)
    if release is not None:
        release(drag.t_release)
    return recorder.finish()


def frame_arrays(recordings: list[Recording], drags: list[Drag], orientation: bool
                 ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The training data of the drags' frame, as :func:`teach_app.learning.training_data.frame_data`
    makes it: ``(T, 2P)`` rows ``[x, dx]`` per demonstration (positions in the landmark's frame,
    with a rotation vector relative to the mean orientation when ``orientation``), and each
    drag's true start and end ``(P,)`` in the same coordinates."""
    local = [r.poses["hand"] if d.landmark is None else pose_relative(d.landmark, r.poses["hand"])
             for r, d in zip(recordings, drags)]
    starts = [p if d.landmark is None else pose_relative(d.landmark, p) for p, d in
              zip([d.start_pose for d in drags], drags)]
    ends = [p if d.landmark is None else pose_relative(d.landmark, p) for p, d in
            zip([d.end_pose for d in drags], drags)]
    if orientation:
        ref = mean_orientation(np.concatenate([p[:, 3:] for p in local]))
        states = [np.hstack([p[:, :3], rotation_vectors(p[:, 3:], ref)]) for p in local]
        starts = [np.concatenate([p[:3], rotation_vectors(p[None, 3:], ref)[0]]) for p in starts]
        ends = [np.concatenate([p[:3], rotation_vectors(p[None, 3:], ref)[0]]) for p in ends]
    else:
        states, starts, ends = [p[:, :3] for p in local], [p[:3] for p in starts], [p[:3] for p in ends]
    demos = [np.hstack([x, estimate_velocity(x, r.dt)]) for x, r in zip(states, recordings)]
    return demos, starts, ends
