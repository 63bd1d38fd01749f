"""Drag events -> uniform-rate demonstrations.

A person demonstrates by dragging a gizmo. The browser sends its pose about every 50 ms, with
jitter; the server solves IK for each and records what the robot *reached*: the
end-effector poses and the joint angles, time-stamped on arrival. :class:`DemonstrationRecorder`
collects those samples over one drag (or several, between "Start" and "Stop demonstration"),
then :meth:`DemonstrationRecorder.finish` turns them into a :class:`Recording`:

- idle time is trimmed: before the first motion, after the last, and between drags (the
  robot stands still there, so cutting the gap keeps the motion continuous);
- every channel is resampled to a uniform step ``dt`` (0.01 s by default) with a
  shape-preserving cubic (PCHIP: passes through every reached sample, no overshoot);
- velocities are the first derivative of a local quadratic least-squares fit over
  ``velocity_window`` seconds (Savitzky-Golay), which does not amplify the sample noise the way
  finite differences of interpolated data do;
- a drag that is too short or too still to be a demonstration raises :class:`RecordingError`
  with a message for the user.

Poses are ``(7,)`` world position (metres) + unit quaternion (w, x, y, z), as in
:mod:`teach_app.poses`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.signal import savgol_filter

from teach_app.poses import quat_continuous, quat_normalise


class RecordingError(ValueError):
    """The recorded samples do not make a demonstration (too short, motionless, empty)."""


@dataclasses.dataclass
class Recording:
    """One demonstration at a uniform rate.

    Attributes:
        t: ``(T,)`` seconds from 0 in steps of ``dt``.
        poses: effector -> ``(T, 7)`` reached world pose.
        joints: joint name -> ``(T,)`` radians.
        velocities: effector -> ``(T, 3)`` linear velocity of the effector, m/s.
        joint_velocities: joint name -> ``(T,)`` rad/s.
        dt: the step, seconds.
        n_raw: number of reached samples it was made from.
    """

    t: np.ndarray
    poses: dict[str, np.ndarray]
    joints: dict[str, np.ndarray]
    velocities: dict[str, np.ndarray]
    joint_velocities: dict[str, np.ndarray]
    dt: float
    n_raw: int

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


def resample(t: np.ndarray, values: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample ``values (N, D)`` taken at increasing times ``t (N,)`` to a uniform step.

    Returns ``(t_uniform (T,), values_uniform (T, D))`` with ``t_uniform`` from 0 to the
    last sample (``t - t[0]``) in steps of ``dt``. Repeated time stamps keep the last value.
    """
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float).reshape(len(t), -1)
    keep = np.append(np.diff(t) > 1e-9, True)  # Last of each run of equal stamps.
    t, values = t[keep] - t[keep][0], values[keep]
    n = int(np.floor(t[-1] / dt + 1e-9)) + 1
    t_uniform = np.arange(n) * dt
    if len(t) == 1:
        return t_uniform, np.repeat(values, n, axis=0)
    if len(t) == 2:  # PCHIP needs 2 points; it is then a straight line, as it should be.
        return t_uniform, values[0] + (values[1] - values[0]) * (t_uniform / t[1])[:, None]
    return t_uniform, PchipInterpolator(t, values, axis=0)(t_uniform)


def estimate_velocity(x: np.ndarray, dt: float, window: float = 0.1) -> np.ndarray:
    """Velocities ``(T, D)`` of uniformly sampled ``x (T, D)`` (step ``dt`` seconds).

    Savitzky-Golay: the slope of a quadratic fitted over ``window`` seconds around each
    sample, so noise is averaged over the window instead of divided by ``dt``.
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    length = min(int(round(window / dt)) | 1, n if n % 2 else n - 1)
    if length < 3:
        return np.gradient(x, dt, axis=0) if n > 1 else np.zeros_like(x)
    return savgol_filter(x, length, polyorder=min(2, length - 1), deriv=1, delta=dt, axis=0, mode="interp")


def trimmed_times(t: np.ndarray, moving: np.ndarray, segment: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Time stamps with idle time removed, and the mask of samples kept.

    ``t (N,)`` are arrival times, ``moving (N-1,)`` tells whether the robot moved between
    samples ``i`` and ``i+1``, ``segment (N,)`` numbers the drag each sample belongs to. Still
    samples before the first motion and after the last are dropped; a still interval
    between two drags is shortened to ``gap`` seconds (the nominal update interval).
    """
    t = np.asarray(t, dtype=float)
    if not np.any(moving):
        return t[:1] - t[0], np.arange(len(t)) == 0
    first = int(np.argmax(moving))
    last = len(moving) - int(np.argmax(moving[::-1]))  # Index of the last sample of the last move.
    steps = np.diff(t)
    between_drags = (np.diff(segment) != 0) & ~moving
    steps = np.where(between_drags, np.minimum(steps, gap), steps)
    new_t = np.concatenate([[0.0], np.cumsum(steps)])
    keep = np.zeros(len(t), dtype=bool)
    keep[first:last + 1] = True
    return new_t[keep] - new_t[first], keep


class DemonstrationRecorder:
    """Collects reached samples of one demonstration and turns them into a :class:`Recording`.

    Args:
        dt: output step, seconds.
        min_duration: shorter motions (after trimming) are rejected, seconds.
        min_travel: a motion whose effectors all move less than this (metres) and turn less
            than ``min_turn`` (radians) is rejected as motionless.
        min_turn: see ``min_travel``.
        still: per-sample displacement (metres) / rotation (radians) below which the robot
            counts as standing still, for trimming idle time.
        gap: nominal update interval kept between two drags, seconds.
        velocity_window: Savitzky-Golay window for velocities, seconds.

    Not thread-safe: the server feeds it from its single drag worker.
    """

    def __init__(self, *, dt: float = 0.01, min_duration: float = 0.2, min_travel: float = 0.005,
                 min_turn: float = 0.05, still: float = 2e-4, gap: float = 0.05,
                 velocity_window: float = 0.1) -> None:
        if dt <= 0:
            raise ValueError(f"dt must be positive seconds, got {dt}")
        self.dt = dt
        self.min_duration = min_duration
        self.min_travel = min_travel
        self.min_turn = min_turn
        self.still = still
        self.gap = gap
        self.velocity_window = velocity_window
        self._t: list[float] = []
        self._segment: list[int] = []
        self._poses: list[dict[str, np.ndarray]] = []
        self._joints: list[dict[str, float]] = []
        self._n_segments = 0

    @property
    def n_samples(self) -> int:
        return len(self._t)

    @property
    def n_segments(self) -> int:
        return self._n_segments

    def begin_segment(self) -> None:
        """Mark the start of a drag; samples added from now on belong to it."""
        self._n_segments += 1

    def add(self, t: float, poses: dict[str, np.ndarray], joints: dict[str, float]) -> None:
        """Add one reached sample: arrival time ``t`` (s), effector -> ``(7,)`` pose, joint angles."""
        if self._n_segments == 0:
            self.begin_segment()
        if self._t and t < self._t[-1]:
            t = self._t[-1]  # Clocks only go forward; equal stamps are merged by resample().
        self._t.append(float(t))
        self._segment.append(self._n_segments)
        self._poses.append({k: np.asarray(v, dtype=float) for k, v in poses.items()})
        self._joints.append({k: float(v) for k, v in joints.items()})

    def clear(self) -> None:
        self.__init__(dt=self.dt, min_duration=self.min_duration, min_travel=self.min_travel,
                      min_turn=self.min_turn, still=self.still, gap=self.gap,
                      velocity_window=self.velocity_window)

    def finish(self) -> Recording:
        """Resample what was collected; raises :class:`RecordingError` if it is no demonstration."""
        if len(self._t) < 2:
            raise RecordingError("Nothing to record: the drag had no motion. Drag the gizmo for at least "
                                 f"{self.min_duration:.1f} s.")
        effectors = list(self._poses[0])
        joint_names = list(self._joints[0])
        t = np.asarray(self._t)
        poses = {e: np.stack([p[e] for p in self._poses]) for e in effectors}  # (N, 7)
        joints = np.array([[j[n] for n in joint_names] for j in self._joints])  # (N, J)
        for e in effectors:
            poses[e][:, 3:] = quat_continuous(quat_normalise(poses[e][:, 3:]))
        step_travel = np.max([np.linalg.norm(np.diff(poses[e][:, :3], axis=0), axis=1) for e in effectors], axis=0)
        step_turn = np.max([_turn(poses[e][:, 3:]) for e in effectors], axis=0)
        moving = (step_travel > self.still) | (step_turn > self.still)
        travel = max(float(np.sum(np.linalg.norm(np.diff(poses[e][:, :3], axis=0), axis=1))) for e in effectors)
        turn = max(float(np.sum(_turn(poses[e][:, 3:]))) for e in effectors)
        if travel < self.min_travel and turn < self.min_turn:
            raise RecordingError(f"Drag not recorded: the robot moved only {travel * 1000:.1f} mm. "
                                 f"Move the gizmo at least {self.min_travel * 1000:.0f} mm.")
        t_trim, keep = trimmed_times(t, moving, np.asarray(self._segment), self.gap)
        if t_trim[-1] < self.min_duration:
            raise RecordingError(f"Drag not recorded: it lasted {t_trim[-1]:.2f} s. Drag for at least "
                                 f"{self.min_duration:.1f} s.")
        stacked = np.concatenate([poses[e][keep] for e in effectors] + [joints[keep]], axis=1)
        t_uniform, values = resample(t_trim, stacked, self.dt)
        out_poses, out_vel = {}, {}
        for i, e in enumerate(effectors):
            block = values[:, 7 * i:7 * i + 7]
            block[:, 3:] = quat_normalise(block[:, 3:])
            out_poses[e] = block
            out_vel[e] = estimate_velocity(block[:, :3], self.dt, self.velocity_window)
        q = values[:, 7 * len(effectors):]
        dq = estimate_velocity(q, self.dt, self.velocity_window)
        return Recording(
            t=t_uniform, poses=out_poses,
            joints={n: q[:, k].copy() for k, n in enumerate(joint_names)},
            velocities=out_vel,
            joint_velocities={n: dq[:, k].copy() for k, n in enumerate(joint_names)},
            dt=self.dt, n_raw=int(np.count_nonzero(keep)),
        )


def _turn(q: np.ndarray) -> np.ndarray:
    """``(N-1,)`` rotation angles (radians) between consecutive unit quaternions ``q (N, 4)``."""
    dots = np.abs(np.sum(q[1:] * q[:-1], axis=1))
    return 2.0 * np.arccos(np.clip(dots, -1.0, 1.0))
