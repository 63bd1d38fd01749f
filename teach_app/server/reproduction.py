"""One reproduction: its landmark frames, its rollout, its joint motion (the data behind
``/reproductions/<i>``), and the DMP drawn beside it.

:func:`task_frames` turns the landmarks' current poses into the Reproducer's
:class:`~teach_app.model.TaskFrame` s (also for orientation models); :class:`Played` holds a
rollout with its IK joint angles and turns it into a session
:class:`~teach_app.session.Reproduction` or a CSV joint trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teach_app.robot import Rig
from teach_app.model import DMP, Reproducer, TaskFrame
from teach_app.poses import matrix_to_pose, matrix_to_quat, pose_to_matrix, quat_conjugate, quat_multiply, quat_to_matrix
from teach_app.session import Reproduction
from teach_app.session.checks import MAX_REPRODUCTION_STEPS
from teach_app.session.exchange import reproduction_csv_text
from teach_app.learning.training_data import WORLD, frame_data, orientations, rotation_vectors

#: A reproduction lasts this many times the demonstrations' mean duration.
DURATION_FACTOR = 2.0


def frame_matrix(session: Any, rig: Rig, frame: str) -> np.ndarray:
    """``(4, 4)`` world pose of a model's frame now: its landmark's pose in the session (as
    moved), else the rig's default; the identity for "world" (or a frame that is no landmark)."""
    if frame == WORLD or frame not in rig.landmarks:
        return np.eye(4)
    pose = session.landmarks.get(frame) if session is not None else None
    return pose_to_matrix(pose) if pose is not None else rig.landmarks[frame].pose


def task_frames(models: dict[str, Any], poses: dict[str, np.ndarray]) -> tuple[dict[str, TaskFrame], np.ndarray | None]:
    """Each frame's :class:`TaskFrame` for a reproduction with the landmarks at ``poses``
    (frame -> ``(4, 4)`` world pose), and the base quaternion of the orientation coordinates
    (None for position models).

    Orientation models (P = 6) hold rotation vectors relative to ``q_landmark q_ref`` of their
    frame (:mod:`teach_app.learning.training_data`). All frames are expressed relative to the first
    frame's base ``C``: frame f's block is rotated by ``D = C^-1 q_landmark q_ref`` and shifted by
    ``log D`` (exact for one frame, first order in the rotation vector for the others).
    """
    p = len(next(iter(models.values())).settings["pos_dims"])
    if p == 3:
        return {f: TaskFrame(m[:3, 3], m[:3, :3]) for f, m in poses.items()}, None
    if p != 6:
        raise ValueError(f"playback needs position (P = 3) or position + orientation (P = 6) models, not P = {p}")
    bases = {f: quat_multiply(matrix_to_quat(poses[f][:3, :3]), np.asarray(r.settings["reference"], dtype=float))
             for f, r in models.items()}
    base = next(iter(bases.values()))
    frames = {}
    for f, m in poses.items():
        d = quat_multiply(quat_conjugate(base), bases[f])
        rotation = np.zeros((6, 6))
        rotation[:3, :3], rotation[3:, 3:] = m[:3, :3], quat_to_matrix(d)
        frames[f] = TaskFrame(np.concatenate([m[:3, 3], rotation_vectors(d[None], np.array([1.0, 0, 0, 0]))[0]]),
                              rotation)
    return frames, base


def roll_out(models: dict[str, Any], poses: dict[str, np.ndarray], start: np.ndarray, joint_names: list[str], *,
             hand: np.ndarray | None = None, controller: str = "extended", n_steps: int | None = None) -> Played:
    """A reproduction of ``models`` (frame -> ``FitResult``) with the landmarks at ``poses``
    (frame -> ``(4, 4)``) from ``start (3,)`` (world, m), its joint angles still to solve
    (:meth:`Played.solve`). ``hand (4,)``: the hand's orientation at the start (orientation
    models need it). ``n_steps`` defaults to :data:`DURATION_FACTOR` times the demonstrations'
    mean length. Raises ``ValueError`` saying what is wrong."""
    start = np.asarray(start, dtype=np.float64).reshape(-1)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"the start point must be 3 finite numbers (x, y, z in metres), got {start.tolist()}")
    frames, base = task_frames(models, poses)
    first = next(iter(models.values())).settings
    x0 = start
    if base is not None:  # the hand's orientation, in the model's coordinates
        if hand is None:
            raise ValueError("an orientation model needs the hand's orientation at the start")
        x0 = np.concatenate([start, rotation_vectors(np.asarray(hand, dtype=np.float64)[None], base)[0]])
    if n_steps is None:
        mean_len = np.mean([r.settings["n_samples"] / max(len(r.settings["demonstrations"]), 1) for r in models.values()])
        n_steps = int(round(DURATION_FACTOR * mean_len))
    if not 1 <= n_steps <= MAX_REPRODUCTION_STEPS:
        raise ValueError(f"the number of steps must be from 1 to {MAX_REPRODUCTION_STEPS}, got {n_steps}"
                         " (give a number of steps within that range)")
    dt = float(first["dt"])
    reproducer = Reproducer({f: r.model() for f, r in models.items()}, pos_dims=first["pos_dims"],
                            vel_dims=first["vel_dims"], dt=dt, controller=controller, frames=frames)
    out = reproducer.rollout(x0, n_steps)
    n = n_steps + 1
    return Played("", np.arange(n) * dt, out.x, out.h, np.zeros((n, len(joint_names))), np.zeros(n, bool),
                  np.zeros(n), np.zeros(n), list(joint_names), x0, reproducer,
                  settings={"controller": controller, "frames": list(models), "dt": dt, "orientation": base is not None,
                            "effector": first["effector"],
                            "landmarks": {f: matrix_to_pose(m).tolist() for f, m in poses.items()}},
                  base=base)


@dataclass(eq=False)  # identity: the arrays have no truth value to compare
class Played:
    """One reproduction in the playback list.

    ``t (T,)`` s; ``x (T, P)`` the rollout in world coordinates: positions (m), and with an
    orientation model (P = 6) rotation vectors relative to ``base`` (rad); ``h (T, K)`` forward
    variable of the first frame; ``q (T, J)`` joint angles in ``joint_names`` order, valid
    where ``q_valid``; ``ik_error (T,)`` m and ``ik_angle_error (T,)`` rad (the rig's mode:
    the racket's face normal). ``perturb`` holds the pushes so far (step ->
    displacement) of the rollout from ``x0``. ``settings`` is what the session keeps with it
    (``"effector"``, ``"controller"``, ...).
    """

    name: str
    t: np.ndarray
    x: np.ndarray
    h: np.ndarray | None
    q: np.ndarray
    q_valid: np.ndarray
    ik_error: np.ndarray
    ik_angle_error: np.ndarray
    joint_names: list[str]
    x0: np.ndarray
    reproducer: Reproducer | None = None
    perturb: dict[int, np.ndarray] = field(default_factory=dict)
    dmp_x: np.ndarray | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    base: np.ndarray | None = None
    stored: Reproduction | None = None  # its record in the session

    @property
    def effector(self) -> str:
        """The effector the IK moves (``settings["effector"]``)."""
        return str(self.settings.get("effector", ""))

    @property
    def controller(self) -> str:
        """``"extended"`` or ``"basic"`` (``settings["controller"]``; empty when unknown)."""
        return str(self.settings.get("controller", ""))

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def positions(self) -> np.ndarray:
        """``(T, 3)`` world positions of the effector, m."""
        return self.x[:, :3]

    def targets(self, k0: int = 0, k1: int | None = None) -> np.ndarray:
        """IK targets of steps ``k0..k1-1``: ``(k1 - k0, 3)`` positions, or ``(k1 - k0, 4, 4)``
        world poses with orientation."""
        x = self.x[k0:k1]
        if self.base is None:
            return x[:, :3]
        out = np.zeros((len(x), 4, 4))
        out[:, :3, :3] = quat_to_matrix(orientations(x[:, 3:6], self.base))
        out[:, :3, 3] = x[:, :3]
        out[:, 3, 3] = 1.0
        return out

    def solve(self, rig: Rig, k0: int, k1: int, q0: dict[str, float] | None = None) -> None:
        """Joint angles for steps ``k0..k1-1`` by IK on ``rig``, warm-started from ``q0`` (else
        from step ``k0 - 1`` when it is solved, else from the rig's last solution)."""
        if q0 is not None:
            rig.reset(q0)
        elif k0 > 0 and self.q_valid[k0 - 1]:
            rig.reset(dict(zip(self.joint_names, self.q[k0 - 1])))
        targets = self.targets(k0, k1)  # only these: playback after a push solves one step a call
        for k, target in zip(range(k0, k1), targets):
            result = rig.solve({self.effector: target})
            self.q[k] = [result.q[j] for j in self.joint_names]
            self.ik_error[k] = result.errors[self.effector]
            self.ik_angle_error[k] = result.angle_errors[self.effector]
            self.q_valid[k] = True

    def csv_bytes(self) -> bytes:
        """The joint trajectory as CSV (``time,<joint>...``; s, rad)."""
        return reproduction_csv_text(self.record(), self.joint_names).encode()

    def record(self) -> Reproduction:
        """For the session: ``x`` as world positions, plus unit quaternions (w, x, y, z) when
        the model has an orientation."""
        x = self.positions if self.base is None else np.hstack([self.positions, orientations(self.x[:, 3:6], self.base)])
        return Reproduction(self.name, self.t, x, {j: self.q[:, i] for i, j in enumerate(self.joint_names)},
                            x[0].copy(), self.settings)


def dmp_positions(session: Any, frame: str, pose: np.ndarray, x0: np.ndarray, n_steps: int,
                  n_kernels: int) -> np.ndarray:
    """``(n_steps + 1, 3)`` world positions of a DMP learned in ``frame`` (at ``pose (4, 4)``
    now) from the session's enabled demonstrations' positions, from the start ``x0 (3,)``."""
    data = frame_data(session, frame)
    tf = TaskFrame(pose[:3, 3], pose[:3, :3])
    dmp = DMP(max(n_kernels, 2)).fit([d[:, :3] for d in data.demos], data.dt)
    return tf.to_world(dmp.rollout(tf.to_local(x0), n_steps).x)
