"""A scripted teacher: demonstrations made through the same path a person's drag takes.

A person drags an effector gizmo; the browser sends its pose about every 50 ms (with jitter);
the server solves IK from the last solution and feeds the *reached* poses and joint angles to
:class:`~teach_app.recording.DemonstrationRecorder`, which resamples them to the app's step.
:class:`ScriptedTeacher` does exactly that with gizmo targets from a script, and adds what
makes a person's demonstrations differ (speed, amplitude and start position, chosen by the
experiment; a little hand tremor and the update jitter, added here). Everything is drawn
from one seeded generator, so a teacher with the same seed demonstrates bit for bit the same.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from teach_app.robot import Rig
from teach_app.poses import matrix_to_pose
from teach_app.recording import DemonstrationRecorder, Recording

#: Nominal update interval of a browser drag, seconds (about 20 Hz).
INTERVAL = 0.05
#: Spread of the update interval (uniform, +/- seconds), as measured on loopback.
JITTER = 0.008


@dataclass
class Tremor:
    """Hand tremor added to the gizmo targets: a few sinusoids of 6-11 Hz with random phases.

    ``amplitude`` metres (per axis, RMS about amplitude / sqrt(2)); ``turn`` radians for the
    orientation of pose targets.
    """

    amplitude: float = 0.001
    turn: float = 0.005
    n_waves: int = 3

    def sample(self, rng: np.random.Generator, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, 3)`` position offsets (m) and ``(N, 3)`` small rotation vectors (rad) at times ``t``."""
        freq = rng.uniform(6.0, 11.0, (self.n_waves, 6))
        phase = rng.uniform(0.0, 2 * np.pi, (self.n_waves, 6))
        waves = np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).sum(1) / np.sqrt(self.n_waves)
        return self.amplitude * waves[:, :3], self.turn * waves[:, 3:]


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotation matrices of ``(N, 3)`` rotation vectors (Rodrigues)."""
    angle = np.linalg.norm(rotvec, axis=1)
    axis = rotvec / np.maximum(angle, 1e-12)[:, None]
    k = np.zeros((len(rotvec), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= np.swapaxes(k, 1, 2)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * k @ k


class ScriptedTeacher:
    """Demonstrates with one effector of ``rig`` as a person dragging its gizmo would.

    Parameters: ``rig`` (its IK state is the robot's: each solve starts from the last one),
    ``effector`` (e.g. "racket", "spoon"), ``seed``, ``dt`` (the app's recording step, s),
    ``tremor`` (None: a steady hand), ``interval`` and ``jitter`` of the drag updates (s).
    """

    def __init__(self, rig: Rig, effector: str, *, seed: int = 0, dt: float = 0.01,
                 tremor: Tremor | None = Tremor(), interval: float = INTERVAL, jitter: float = JITTER) -> None:
        if effector not in rig.effectors:
            raise ValueError(f"{rig.name} has no effector {effector!r}; use one of {rig.effectors}")
        self.rig, self.effector, self.dt = rig, effector, float(dt)
        self.rng = np.random.default_rng(seed)
        self.tremor, self.interval, self.jitter = tremor, float(interval), float(jitter)

    def move_to(self, target: np.ndarray) -> np.ndarray:
        """Bring the effector to ``target`` ((3,) or (4, 4)) without recording (the person drags
        it there with "Record drags" off); returns the reached ``(4, 4)`` world pose."""
        self.rig.reset(self.rig.ready_q)
        result = self.rig.solve({self.effector: target}, restarts=4)
        return result.poses[self.effector]

    def event_times(self, duration: float) -> np.ndarray:
        """Arrival times ``(N,)`` of the drag updates over ``duration`` seconds (the last one
        exactly at ``duration``, as the gizmo is released where the motion ends)."""
        n = int(np.ceil(duration / self.interval)) + 4
        steps = self.interval + self.rng.uniform(-self.jitter, self.jitter, n)
        t = np.cumsum(steps)
        t = t[t < duration - 0.5 * self.interval]
        return np.append(t, duration)

    def demonstrate(self, path: Callable[[np.ndarray], np.ndarray], duration: float) -> Recording:
        """Record one drag: the gizmo follows ``path(u)`` for ``u = t / duration`` in [0, 1]
        (``(N,)`` -> ``(N, 3)`` positions or ``(N, 4, 4)`` poses, world frame), plus tremor.

        The robot must already be at the path's start (:meth:`move_to`); raises
        :class:`~teach_app.recording.RecordingError` if the drag makes no demonstration.
        """
        t = self.event_times(float(duration))
        targets = np.asarray(path(t / duration), dtype=np.float64)
        if self.tremor is not None:
            shake, turn = self.tremor.sample(self.rng, t)
            if targets.ndim == 2:
                targets = targets + shake
            else:
                targets = targets.copy()
                targets[:, :3, 3] += shake
                targets[:, :3, :3] = _rotation(turn) @ targets[:, :3, :3]
        recorder = DemonstrationRecorder(dt=self.dt)
        recorder.begin_segment()  # the server adds the pose where the drag starts, at its start
        recorder.add(0.0, self._reached(self.rig.fk()), self.rig.q)
        for time, target in zip(t, targets):
            result = self.rig.solve({self.effector: target})
            recorder.add(float(time), self._reached(result.poses), result.q)
        return recorder.finish()

    @staticmethod
    def _reached(poses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {e: matrix_to_pose(T) for e, T in poses.items()}


def minimum_jerk(u: np.ndarray) -> np.ndarray:
    """The minimum-jerk timing ``10u^3 - 15u^4 + 6u^5`` of ``u`` in [0, 1]: at rest at both ends,
    fastest in the middle (how a person moves from one point to another)."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u ** 2)
