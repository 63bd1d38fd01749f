"""The table-tennis scene of the strokes experiment and its scripted demonstrations.

The WAM hits a ball held still on a stick (the ``ball`` landmark of robots/wam/rig.toml) with
two kinds of forehand stroke, from two start regions (ball frame, metres):

- topspin: from low behind the ball, brushing up through it, the face closed (tilted down);
- drive: from behind at the ball's height, flat through it, the face nearly vertical.

A stroke is a parabola through the ball (:func:`stroke_path`) with minimum-jerk timing, so the
racket is fastest at the impact, and its face normal turns with the swing. A person never
repeats a stroke exactly: each demonstration draws its own speed, amplitude, start offset and
aim (:class:`StrokeStyle`), and the teacher adds tremor and the drag's update jitter.
No scene is published for the experiment: all numbers here are our estimates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teach_app.experiments.teacher import ScriptedTeacher, minimum_jerk
from teach_app.robot import Rig, load_rig
from teach_app.poses import matrix_to_pose
from teach_app.session import Session

EFFECTOR = "racket"
BALL = "ball"


@dataclass(frozen=True)
class Stroke:
    """A kind of stroke: ``start``/``end`` (3,) in the ball frame (m), face-normal elevation and
    azimuth (rad) at start, impact and end, nominal ``duration`` (s)."""

    name: str
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    elevation: tuple[float, float, float]
    azimuth: tuple[float, float, float]
    duration: float


STROKES = (
    Stroke("topspin", (-0.20, -0.14, -0.24), (0.10, 0.10, 0.22), (-0.55, -0.45, -0.35), (0.45, 0.0, -0.3), 1.8),
    Stroke("drive", (-0.28, -0.22, 0.00), (0.14, 0.16, 0.04), (-0.12, -0.08, -0.05), (0.55, 0.0, -0.35), 1.6),
)


@dataclass(frozen=True)
class StrokeStyle:
    """How one demonstration departs from its stroke: speed factor (duration / nominal),
    amplitude factor, start offset (3,) m (fading out before the impact), aim offset (3,) m
    (the whole stroke passes that far from the ball's centre), face tilt offset (rad)."""

    speed: float = 1.0
    amplitude: float = 1.0
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    aim: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tilt: float = 0.0

    @classmethod
    def draw(cls, rng: np.random.Generator) -> StrokeStyle:
        """A person's variability: speed +/- 8 %, amplitude +/- 6 %, start 1.5 cm, aim 4 mm,
        face 0.03 rad (one standard deviation each)."""
        return cls(float(np.exp(rng.normal(0.0, 0.08))), float(1.0 + rng.normal(0.0, 0.06)),
                   tuple(rng.normal(0.0, 0.015, 3)), tuple(rng.normal(0.0, 0.004, 3)), float(rng.normal(0.0, 0.03)))


def face_normal(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """``(N, 3)`` unit face normals: azimuth about z from +x (towards the table), elevation up."""
    c = np.cos(elevation)
    return np.stack([c * np.cos(azimuth), c * np.sin(azimuth), np.sin(elevation)], axis=-1)


def _align(reference: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations: ``reference (3, 3)`` turned the least way that puts its x axis
    (the racket's face normal) on each of ``normals (N, 3)``."""
    n0 = reference[:, 0]
    axis = np.cross(n0, normals)
    s = np.linalg.norm(axis, axis=1)
    c = normals @ n0
    k = np.zeros((len(normals), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= np.swapaxes(k, 1, 2)
    turn = np.eye(3) + k + k @ k / (1.0 + c)[:, None, None]  # Rodrigues with unnormalised axis
    turn[s < 1e-12] = np.eye(3)
    return turn @ reference


def stroke_path(stroke: Stroke, style: StrokeStyle, ball: np.ndarray, reference: np.ndarray):
    """``path(u)`` -> ``(N, 4, 4)`` world racket targets for ``u`` in [0, 1] (the teacher's input).

    Quadratic Bezier from start to end through the ball at the middle, minimum-jerk timing.
    ``ball (4, 4)`` is the ball's pose, ``reference (3, 3)`` the racket orientation whose face
    normal is turned to the stroke's.
    """
    start = np.array(stroke.start) * style.amplitude
    end = np.array(stroke.end) * style.amplitude
    control = -0.5 * (start + end)  # puts the curve's middle on the ball
    elevation = np.array(stroke.elevation) + style.tilt
    azimuth = np.array(stroke.azimuth)

    def path(u: np.ndarray) -> np.ndarray:
        s = minimum_jerk(np.asarray(u, dtype=np.float64))[:, None]
        local = (1 - s) ** 2 * start + 2 * s * (1 - s) * control + s ** 2 * end
        local = local + np.array(style.aim) + np.array(style.start) * np.maximum(0.0, 1.0 - 2.0 * s) ** 2
        knots = np.array([0.0, 0.5, 1.0])
        el = np.interp(s[:, 0], knots, elevation)
        az = np.interp(s[:, 0], knots, azimuth)
        out = np.repeat(np.eye(4)[None], len(s), axis=0)
        out[:, :3, 3] = local @ ball[:3, :3].T + ball[:3, 3]
        out[:, :3, :3] = _align(reference, face_normal(el, az) @ ball[:3, :3].T)
        return out

    return path


def start_pose(stroke: Stroke, ball: np.ndarray, reference: np.ndarray, offset=(0.0, 0.0, 0.0),
               tilt: float = 0.0) -> np.ndarray:
    """``(4, 4)`` world racket pose at the start of ``stroke``, moved by ``offset`` (ball frame)."""
    return stroke_path(stroke, StrokeStyle(start=tuple(offset), tilt=tilt), ball, reference)(np.zeros(1))[0]


def racket_reference(rig: Rig) -> np.ndarray:
    """The racket orientation of the ready pose, ``(3, 3)``: every target turns it."""
    return rig.fk(rig.ready_q)[EFFECTOR][:3, :3]


def build_session(n_per_stroke: int = 4, *, seed: int = 7, dt: float = 0.01
                  ) -> tuple[Session, list[str]]:
    """The strokes session: ``n_per_stroke`` demonstrations of each stroke in random order,
    named "stroke 1", ... (no labels); returns it with the hidden stroke kinds, in order."""
    rig = load_rig("wam")
    rng = np.random.default_rng(seed)
    teacher = ScriptedTeacher(rig, EFFECTOR, seed=seed + 1, dt=dt)
    ball = rig.landmarks[BALL].pose
    reference = racket_reference(rig)
    kinds = [STROKES[i] for i in rng.permutation(np.repeat(np.arange(len(STROKES)), n_per_stroke))]
    session = Session.new("wam")
    ball_pose = matrix_to_pose(ball)
    session.set_landmark(BALL, ball_pose)
    for i, stroke in enumerate(kinds):
        style = StrokeStyle.draw(rng)
        path = stroke_path(stroke, style, ball, reference)
        teacher.move_to(path(np.zeros(1))[0])
        recording = teacher.demonstrate(path, stroke.duration * style.speed)
        session.add_demonstration(recording.t, recording.poses, recording.joints, {BALL: ball_pose},
                                  name=f"stroke {i + 1}", source="script")
    return session, [s.name for s in kinds]
