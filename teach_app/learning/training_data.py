"""Task-space training data of a session: one data set per landmark frame (docs/method.md 1 and 4).

For every landmark frame (or the world frame ``"world"`` when the demonstrations recorded no
landmark), each enabled demonstration becomes one ``(T, 2P)`` array ``[x, dx]``:

- ``x``: the effector position (P = 3) in the landmark's frame, ``R^T (x_world - o)``, with the
  landmark pose ``(o, R)`` recorded with that demonstration; with ``orientation=True`` also the
  effector orientation as a rotation vector (P = 6, for the WAM's racket), see below;
- ``dx``: its time derivative, estimated with the recorder's own estimator
  (:func:`teach_app.recording.estimate_velocity`: the slope of a local quadratic over 0.1 s).
  Sessions store poses only, not velocities; the landmark is still during a demonstration, so
  this equals ``R^T dx_world``.

Orientation **(docs/method.md section 1, our choice)**: the rotation vector (log map) relative to a
reference orientation ``q_ref``, the mean orientation (chordal L2 mean) of all samples of the
frame: ``r = log(q_ref^-1 q)``, in the reference's axes. Any reproduced ``r`` maps back to the
unit quaternion ``q = q_ref exp(r)``, so a reproduction always gives a valid orientation, and
nothing flips sign as long as the demonstrations stay within half a turn of their mean. The
rotation vector does not depend on the landmark's rotation: a frame with P = 6 is carried to
the world with the position block rotated and the orientation block relative to
``q_landmark q_ref``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from teach_app.recording import estimate_velocity
from teach_app.robot.config import load_rig_config
from teach_app.session import Session, demonstration_in_frame

#: Name of the frame used when the demonstrations recorded no landmark.
WORLD = "world"
#: A demonstration shorter than this (0.1 s at 100 Hz) holds no usable motion: it is skipped.
MIN_SAMPLES = 10


@dataclass
class FrameData:
    """The training data of one frame.

    Attributes:
        frame: landmark name, or ``"world"``.
        demos: one ``(T_m, 2P)`` float64 array ``[x, dx]`` per demonstration (m, m/s; rad, rad/s).
        pos_dims: the P columns of ``x``.
        vel_dims: the P columns of ``dx``.
        dt: time step of the demonstrations, seconds.
        effector: the effector whose motion this is.
        reference: ``(4,)`` quaternion (w, x, y, z) in the frame that the rotation vectors are
            relative to (``orientation=True``), else None.
        names: the demonstrations used, in order.
        notes: what was left out and why (shown to the user).
    """

    frame: str
    demos: list[np.ndarray]
    pos_dims: list[int]
    vel_dims: list[int]
    dt: float
    effector: str = ""
    reference: np.ndarray | None = None
    names: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def orientation(self) -> bool:
        return self.reference is not None

    @property
    def n_samples(self) -> int:
        return int(sum(len(d) for d in self.demos))

    def to_dict(self) -> dict[str, Any]:
        """Plain arrays, lists and strings (what crosses to the worker process)."""
        return {"frame": self.frame, "demos": [np.asarray(d) for d in self.demos],
                "pos_dims": list(self.pos_dims), "vel_dims": list(self.vel_dims), "dt": float(self.dt),
                "effector": self.effector, "reference": self.reference, "names": list(self.names),
                "notes": list(self.notes)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FrameData:
        return cls(**d)


def session_frames(session: Session) -> list[str]:
    """The frames to learn in: the landmarks recorded with the enabled demonstrations (the
    robot's landmarks first, in its rig.toml order), or ``["world"]`` when there are none."""
    recorded: dict[str, None] = {}
    for demo in session.enabled_demonstrations():
        recorded.update(dict.fromkeys(demo.landmarks))
    rig_order = [name for name in _rig_landmarks(session.robot) if name in recorded]
    return rig_order + [n for n in recorded if n not in rig_order] or [WORLD]


def frame_effector(session: Session, frame: str) -> str:
    """The effector a frame constrains: the landmark's effector in rig.toml; for another frame
    (e.g. "world") the first effector every enabled demonstration recorded, preferring one
    that a landmark constrains (the task's effector, e.g. the spoon rather than the free hand)."""
    landmarks = _rig_landmarks(session.robot)
    if frame in landmarks:
        return landmarks[frame]
    demos = session.enabled_demonstrations()
    recorded = list(demos[0].poses) if demos else []
    common = [e for e in dict.fromkeys([*landmarks.values(), *recorded]) if all(e in d.poses for d in demos)]
    if not common:
        raise ValueError("the enabled demonstrations share no effector: record them with the same robot")
    return common[0]


def mean_start(session: Session, effector: str | None) -> np.ndarray | None:
    """The default start point of a reproduction ``(3,)`` (world, m): the mean first position of
    ``effector`` over the enabled demonstrations that recorded it; None when there are none."""
    starts = [d.poses[effector][0, :3] for d in session.enabled_demonstrations() if effector in d.poses]
    return np.mean(starts, axis=0) if starts else None


def frame_data(session: Session, frame: str = WORLD, *, effector: str | None = None,
               orientation: bool = False) -> FrameData:
    """The training data of ``frame`` (a landmark name or ``"world"``) from the session's
    enabled demonstrations.

    Demonstrations shorter than :data:`MIN_SAMPLES`, or without a pose for the landmark, are
    left out with a note. Raises ``ValueError`` saying what to do when none is left.
    """
    demos = session.enabled_demonstrations()
    if not demos:
        raise ValueError("no enabled demonstrations: record one or enable one in the list")
    effector = effector or frame_effector(session, frame)
    landmark = None if frame == WORLD else frame
    notes, used = [], []
    for demo in demos:
        if demo.n_samples < MIN_SAMPLES:
            notes.append(f"{demo.name!r} left out: {demo.n_samples} samples, a demonstration needs at "
                         f"least {MIN_SAMPLES}")
        elif effector not in demo.poses:
            notes.append(f"{demo.name!r} left out: no pose of effector {effector!r}")
        elif landmark is not None and landmark not in demo.landmarks:
            notes.append(f"{demo.name!r} left out: no pose of landmark {landmark!r} recorded with it")
        else:
            used.append(demo)
    if not used:
        raise ValueError(f"no demonstration can be learned in frame {frame!r} ("
                         + "; ".join(notes) + "): record longer demonstrations")
    poses = [demonstration_in_frame(d, effector, landmark) for d in used]
    dts = np.array([d.dt for d in used])
    reference = None
    if orientation:
        reference = mean_orientation(np.concatenate([p[:, 3:] for p in poses]))
        states = [np.hstack([p[:, :3], rotation_vectors(p[:, 3:], reference)]) for p in poses]
    else:
        states = [p[:, :3] for p in poses]
    out = [np.hstack([x, estimate_velocity(x, dt)]) for x, dt in zip(states, dts)]
    if dts.max() - dts.min() > 1e-3 * dts.min():
        notes.append(f"time steps differ ({dts.min():.4g} to {dts.max():.4g} s); reproductions use "
                     f"{np.median(dts):.4g} s")
    p = out[0].shape[1] // 2
    return FrameData(frame, out, list(range(p)), list(range(p, 2 * p)), float(np.median(dts)), effector,
                     reference, [d.name for d in used], notes)


def training_data(session: Session, frames: Sequence[str] | None = None, *,
                  orientation: bool = False) -> list[FrameData]:
    """:func:`frame_data` of every frame (default :func:`session_frames`); raises ``ValueError``."""
    return [frame_data(session, f, orientation=orientation) for f in (frames or session_frames(session))]


def mean_orientation(quats: np.ndarray) -> np.ndarray:
    """Chordal L2 mean ``(4,)`` (w >= 0) of unit quaternions ``(N, 4)`` (w, x, y, z)."""
    q = Rotation.from_quat(quats, scalar_first=True).mean().as_quat(scalar_first=True)
    return q if q[0] >= 0 else -q


def rotation_vectors(quats: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``(N, 3)`` rotation vectors ``log(reference^-1 q)`` (radians, at most pi) of ``(N, 4)``
    quaternions relative to ``reference (4,)``."""
    ref = Rotation.from_quat(reference, scalar_first=True)
    return (ref.inv() * Rotation.from_quat(quats, scalar_first=True)).as_rotvec()


def orientations(rotvecs: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(N, 4)`` (w, x, y, z) ``reference exp(r)`` of rotation vectors ``(N, 3)``:
    the inverse of :func:`rotation_vectors` (e.g. for a reproduced orientation)."""
    ref = Rotation.from_quat(reference, scalar_first=True)
    return (ref * Rotation.from_rotvec(rotvecs)).as_quat(scalar_first=True)


def _rig_landmarks(robot: str) -> dict[str, str]:
    """Landmark name -> the effector it constrains, from the robot's rig.toml (empty if unknown)."""
    try:
        return {name: lm.effector for name, lm in load_rig_config(robot).landmarks.items()}
    except (ValueError, OSError):
        return {}
