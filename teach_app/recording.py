"""Drag events -> uniform-rate demonstrations.

A person demonstrates by dragging a gizmo. The browser sends its pose when the pointer moves
(20-60 times a second, with jitter; nothing while the pointer stands still); the server solves
IK for each and records what the robot *reached*: the end-effector poses and the joint angles,
time-stamped on arrival, and the release. :class:`DemonstrationRecorder` collects those
samples over one drag (or several, between "Start" and "Stop demonstration"), then
:meth:`DemonstrationRecorder.finish` turns them into a :class:`Recording`:

- every channel is resampled to a uniform step ``dt`` (0.01 s by default) with a
  shape-preserving cubic (PCHIP: passes through every reached sample, no overshoot);
- the demonstration ends where the person stopped: the release is a sample (the robot stood
  at its last pose until then), and the motion comes to rest there. A hold before the release
  is shortened to ``rest`` seconds (its time compressed, so it still ends on the released
  pose); a drag released while moving gets ``rest`` seconds at the released pose. Every
  demonstration thus ends with the same short rest, which the model learns as its end;
- idle time before the first motion is cut (``lead`` seconds of it are kept); a pause during
  the motion (or between two drags) is shortened to ``pause`` seconds: only the part below
  the still speed is compressed, so the slowing down and the speeding up stay as they were;
- "still" is judged on the speed over ``still_window`` seconds (the slope of a local
  quadratic), below ``still_speed`` (or a tenth of the peak speed, if smaller): the
  millimetre noise of the reached poses and the jitter of the arrival times do not count as
  motion;
- velocities are the first derivative of a local quadratic least-squares fit over
  ``velocity_window`` seconds (Savitzky-Golay), which does not amplify the sample noise the way
  finite differences of interpolated data do and, its weights being one-signed, never
  overshoots where the motion stops at once (a release while moving);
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


#: Default Savitzky-Golay window for velocities, seconds (README, "Recording": measured on
#: person-like drags at 20-60 Hz with jitter and millimetre noise).
VELOCITY_WINDOW = 0.15


def estimate_velocity(x: np.ndarray, dt: float, window: float = VELOCITY_WINDOW, *, at_rest: bool = True) -> np.ndarray:
    """Velocities ``(T, D)`` of uniformly sampled ``x (T, D)`` (step ``dt`` seconds).

    Savitzky-Golay: the slope of a quadratic fitted over ``window`` seconds around each
    sample, so noise is averaged over the window instead of divided by ``dt``. ``at_rest``:
    the motion rests before its first sample and after its last (demonstrations do: the
    recorder makes them end at rest), so the window is padded with the end samples there;
    otherwise a quadratic is fitted to the first and last windows (which makes up a
    velocity at a resting end, e.g. backwards at a minimum-jerk start).
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    if x.size == 0:
        return np.zeros_like(x)
    length = int(round(window / dt)) | 1
    if not at_rest:
        length = min(length, n if n % 2 else n - 1)
    if length < 3 or n < 2:
        return np.gradient(x, dt, axis=0) if n > 1 else np.zeros_like(x)
    return savgol_filter(x, length, polyorder=2, deriv=1, delta=dt, axis=0, mode="nearest" if at_rest else "interp")


def still_runs(moving: np.ndarray) -> list[tuple[int, int]]:
    """``[(begin, end), ...]`` half-open index ranges of the runs of ``~moving`` (``(T,)`` bool)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[1], moving.astype(np.int8), [1]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def kept_samples(moving: np.ndarray, *, lead: int, pause: int, rest: int) -> np.ndarray:
    """Indices into ``T`` uniform samples (``moving (T,)``: the effector moves at the sample)
    that make the demonstration; an index may repeat (the rest padded at the end).

    Before the first motion ``lead`` samples are kept; a still run during the motion longer
    than ``pause`` samples is compressed to ``pause`` (evenly spaced samples of it, so its
    ends and the path stay continuous); the still run after the last motion is compressed to
    ``rest`` samples, or padded with the last sample up to ``rest``, so the motion always comes
    to rest on the last pose.
    """
    n = len(moving)
    runs = still_runs(moving)
    first, last = int(np.argmax(moving)), n - 1 - int(np.argmax(moving[::-1]))
    parts = [np.arange(max(first - lead, 0), first)]
    at = first
    for begin, end in runs:
        if begin <= first or end > last:
            continue
        parts.append(np.arange(at, begin))
        length = end - begin
        if length > pause:
            parts.append(np.round(np.linspace(begin, end - 1, pause)).astype(int))
        else:
            parts.append(np.arange(begin, end))
        at = end
    parts.append(np.arange(at, last + 1))
    tail = n - 1 - last
    if tail >= rest:
        parts.append(np.round(np.linspace(last + 1, n - 1, rest)).astype(int))
    else:
        parts.append(np.concatenate([np.arange(last + 1, n), np.full(rest - tail, n - 1)]))
    return np.concatenate(parts).astype(int)


class DemonstrationRecorder:
    """Collects reached samples of one demonstration and turns them into a :class:`Recording`.

    Args:
        dt: output step, seconds.
        min_duration: motions shorter than this (from the first to the last motion, pauses
            shortened) are rejected, seconds.
        min_travel: a motion whose effectors all stay within this distance of their start
            (metres) and turn less than ``min_turn`` (radians) is rejected as motionless.
        min_turn: see ``min_travel``.
        still_speed: an effector slower than this (m/s; or than a tenth of the drag's peak
            speed, if smaller) and turning slower than ``still_turn`` (rad/s) stands still.
        still_turn: see ``still_speed``.
        still_window: the window of the speed that decides "still", seconds.
        still_radius: a rest extends over the samples within this distance (m; or 3x the
            rest's own spread, if larger) of where it rests.
        lead: idle time kept before the first motion, seconds.
        pause: a pause during the motion (or between two drags) is shortened to this, seconds.
        rest: the demonstration ends with this long a rest at the released pose, seconds.
        velocity_window: Savitzky-Golay window for velocities, seconds.

    Not thread-safe: the server feeds it from its single drag worker.
    """

    def __init__(self, *, dt: float = 0.01, min_duration: float = 0.2, min_travel: float = 0.005,
                 min_turn: float = 0.05, still_speed: float = 0.02, still_turn: float = 0.1,
                 still_window: float = 0.3, still_radius: float = 0.002, lead: float = 0.0, pause: float = 0.2, rest: float = 0.3,
                 velocity_window: float = VELOCITY_WINDOW) -> None:
        if dt <= 0:
            raise ValueError(f"dt must be positive seconds, got {dt}")
        for name, value in (("lead", lead), ("pause", pause), ("rest", rest)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0 seconds, got {value}")
        self._options = dict(dt=dt, min_duration=min_duration, min_travel=min_travel, min_turn=min_turn,
                             still_speed=still_speed, still_turn=still_turn, still_window=still_window,
                             still_radius=still_radius,
                             lead=lead, pause=pause, rest=rest, velocity_window=velocity_window)
        self.dt = dt
        self.min_duration = min_duration
        self.min_travel = min_travel
        self.min_turn = min_turn
        self.still_speed = still_speed
        self.still_turn = still_turn
        self.still_window = still_window
        self.still_radius = still_radius
        self.lead, self.pause, self.rest = lead, pause, rest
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

    def release(self, t: float) -> None:
        """The drag ended at time ``t`` (s): the robot stood at its last reached pose until then
        (a hold before the release is part of the demonstration). Without samples, nothing."""
        if self._t and t > self._t[-1]:
            self.add(t, self._poses[-1], self._joints[-1])

    def clear(self) -> None:
        self.__init__(**self._options)

    def finish(self) -> Recording:
        """Resample what was collected; raises :class:`RecordingError` if it is no demonstration."""
        if len(self._t) < 2:
            raise RecordingError("Nothing to record: the drag had no motion. Drag the gizmo for at least "
                                 f"{self.min_duration:.1f} s.")
        effectors = list(self._poses[0])
        joint_names = list(self._joints[0])
        t = np.asarray(self._t)
        poses = {e: np.stack([p[e] for p in self._poses]) for e in effectors}  # (N, 7)
        joints = np.array([[j[n] for n in joint_names] for j in self._joints]).reshape(len(t), len(joint_names))
        for e in effectors:
            poses[e][:, 3:] = quat_continuous(quat_normalise(poses[e][:, 3:]))
        stacked = np.concatenate([poses[e] for e in effectors] + [joints], axis=1)
        t_uniform, values = resample(t, stacked, self.dt)
        blocks = [values[:, 7 * i:7 * i + 7] for i in range(len(effectors))]
        travel = max(float(np.linalg.norm(b[:, :3] - b[0, :3], axis=1).max()) for b in blocks)
        turn = max(float(np.max(_turn_from(b[:, 3:], b[0, 3:]))) for b in blocks)
        if travel < self.min_travel and turn < self.min_turn:
            raise RecordingError(f"Drag not recorded: the robot moved only {travel * 1000:.1f} mm. "
                                 f"Move the gizmo at least {self.min_travel * 1000:.0f} mm.")
        moving = self._moving(blocks)
        if not np.any(moving):
            raise RecordingError(f"Drag not recorded: the robot moved only {travel * 1000:.1f} mm. "
                                 f"Move the gizmo at least {self.min_travel * 1000:.0f} mm.")
        first, last = int(np.argmax(moving)), len(moving) - 1 - int(np.argmax(moving[::-1]))
        steps = lambda seconds: int(round(seconds / self.dt))  # noqa: E731
        keep = kept_samples(moving, lead=steps(self.lead), pause=steps(self.pause), rest=steps(self.rest))
        cut = sum(max(end - begin - steps(self.pause), 0) for begin, end in still_runs(moving)
                  if begin > first and end <= last)
        motion = (last - first - cut) * self.dt  # from the first to the last motion, pauses shortened
        if motion < self.min_duration:
            raise RecordingError(f"Drag not recorded: it lasted {max(motion, 0.0):.2f} s. Drag for at least "
                                 f"{self.min_duration:.1f} s.")
        values = values[keep]
        t_out = np.arange(len(values)) * self.dt
        out_poses, out_vel = {}, {}
        for i, e in enumerate(effectors):
            block = values[:, 7 * i:7 * i + 7]
            block[:, 3:] = quat_normalise(block[:, 3:])
            out_poses[e] = block
            out_vel[e] = estimate_velocity(block[:, :3], self.dt, self.velocity_window)
        q = values[:, 7 * len(effectors):]
        dq = estimate_velocity(q, self.dt, self.velocity_window)
        return Recording(
            t=t_out, poses=out_poses,
            joints={n: q[:, k].copy() for k, n in enumerate(joint_names)},
            velocities=out_vel,
            joint_velocities={n: dq[:, k].copy() for k, n in enumerate(joint_names)},
            dt=self.dt, n_raw=len(t),
        )

    def _moving(self, blocks: list[np.ndarray]) -> np.ndarray:
        """``(T,)``: at each uniform sample, does any effector move (speed or turn rate over
        ``still_window`` above the still thresholds)?"""
        speeds = np.stack([np.linalg.norm(estimate_velocity(b[:, :3], self.dt, self.still_window), axis=1)
                           for b in blocks])
        # |dq/dt| of a unit quaternion is half the angular speed.
        turns = np.stack([2.0 * np.linalg.norm(estimate_velocity(b[:, 3:], self.dt, self.still_window), axis=1)
                          for b in blocks])
        # A tenth of the drag's peak (over all effectors): a slow demonstration is not all still;
        # but never below a tenth of the threshold (rounding errors are no motion).
        v_still = min(self.still_speed, max(0.1 * float(speeds.max()), 0.1 * self.still_speed))
        w_still = min(self.still_turn, max(0.1 * float(turns.max()), 0.1 * self.still_turn))
        moving = np.any((speeds > v_still) | (turns > w_still), axis=0)
        return _widen_still(moving, np.concatenate([b[:, :3] for b in blocks], axis=1), self.still_radius)


def _widen_still(moving: np.ndarray, x: np.ndarray, radius: float) -> np.ndarray:
    """``moving (T,)`` with every still run widened over the neighbouring samples that stay
    near where it rests: within ``radius`` (or 3x the run's own spread, if larger) of its
    median position, ``x (T, C)`` all effectors' positions (m). The speed over a window
    starts counting a sudden start or stop as motion half a window early (late); the
    positions say where the rest really ends."""
    moving = moving.copy()
    for begin, end in still_runs(moving):
        ref = np.median(x[begin:end], axis=0)
        near = np.linalg.norm(x - ref, axis=1)
        tol = max(radius, 3.0 * float(np.median(near[begin:end])))
        while begin > 0 and near[begin - 1] < tol:
            begin -= 1
        while end < len(x) and near[end] < tol:
            end += 1
        moving[begin:end] = False
    return moving


def _turn_from(q: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """``(N,)`` rotation angles (radians) from unit quaternion ``q0 (4,)`` to each of ``q (N, 4)``."""
    return 2.0 * np.arccos(np.clip(np.abs(q @ q0), -1.0, 1.0))
