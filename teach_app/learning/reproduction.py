"""The reproduction service: a session's models, its landmarks where they are now and a start
point -> a reproduction with its joint motion, kept in the session (docs/method.md 3).

The page's Reproduce (``teach_app.server.reproducing``) and ``teach-app reproduce``
(:func:`teach_app.cli.commands.reproduce_session`) both take the same three steps:

1. :func:`prepare` reads the session (the page holds its lock for this only): the models and
   their settings, checked; the effector; each model frame's landmark pose now
   (:func:`frame_matrix`); the start (default :func:`default_start`); the hand's orientation
   and the joint angles the IK starts from, both those of the robot as it stands (the
   command line's robot stands at its ready pose, as the page's does when a session opens).
2. :func:`roll_out` (slow; no session access): the :class:`~teach_app.model.Reproducer` of
   those frames (:func:`reproducer`), its rollout until the motion comes to rest at the learned
   end (an orientation model from the orientation it expects at the start:
   :func:`~teach_app.model.start_state.expected_start`), at most :func:`default_steps`
   steps (or over a given number of steps; :meth:`Played.roll_out`, the one call of the
   rollout) and the IK joint motion (:meth:`Played.solve`).
3. :func:`keep` names it ("Reproduction <n> (<controller>)", never a name already used) and
   stores it in the session (:func:`update_stored` once it was pushed while played).

:func:`stored_items` makes the session's stored reproductions playable again;
:func:`dmp_positions` is the DMP the page may draw beside a reproduction (these three in
:mod:`teach_app.learning.keeping`). A TP-HMM's reproduction stays in the region the
demonstrations cover (so does one of several per-frame HMMs) and says why it stopped or missed
the end (:attr:`Played.problem`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teach_app.learning.fitting import FitResult
from teach_app.learning.training_data import (
    WORLD, frame_effector, mean_start, orientations, session_frames,
)
from teach_app.learning.landmark_models import (
    PER_FRAME, TP_HMM, demonstrated_region, judge, per_frame_goal, task_frames, tp_model,
)
from teach_app.model import Region, Reproducer, TaskFrame
from teach_app.model.arrival import reproduce_until_rest
from teach_app.model.start_state import expected_start
from teach_app.poses import matrix_to_pose, matrix_to_quat, pose_to_matrix, quat_to_matrix
from teach_app.robot import Rig
from teach_app.session import Reproduction, Session
from teach_app.session.checks import MAX_REPRODUCTION_STEPS
from teach_app.session.exchange import reproduction_csv_text

#: The fit's settings (:attr:`teach_app.learning.fitting.FitResult.settings`) a model needs for a
#: reproduction; an orientation model (6 position dims) also needs "reference", and the default
#: number of steps "n_samples" and "demonstrations".
REPRODUCTION_SETTINGS = ("effector", "pos_dims", "vel_dims", "dt")
#: A reproduction lasts until the motion rests at the learned end; one that never does stops at
#: this many times the demonstrations' mean duration (with a message saying so).
BOUND_FACTOR = 3.0
#: An IK missing the reproduced positions by more than this (m) is reported (:attr:`Played.problem`).
IK_TOLERANCE = 0.01
NO_MODEL = ("no model yet: record demonstrations and wait for the fit "
            "(on the command line: `teach-app fit SESSION --out SESSION`)")


# -- 1. what a reproduction starts from ---------------------------------------------------------

def frame_matrix(session: Session | None, rig: Rig, frame: str) -> np.ndarray:
    """``(4, 4)`` world pose of a model's frame now: its landmark's pose in the session (as
    moved), else the rig's default; the identity for "world" (or a frame that is no landmark)."""
    if frame == WORLD or frame not in rig.landmarks:
        return np.eye(4)
    pose = session.landmarks.get(frame) if session is not None else None
    return pose_to_matrix(pose) if pose is not None else rig.landmarks[frame].pose


def stored_models(session: Session) -> dict[str, FitResult]:
    """The session's models as ``{frame: FitResult}``."""
    return {f: FitResult.from_record(f, rec) for f, rec in session.models.items()}


def check_models(models: Mapping[str, FitResult], *, n_steps: int | None = None) -> None:
    """Raise ``ValueError`` saying what to do when there is no model or one lacks the fit's
    settings a reproduction needs (with ``n_steps`` None also those of :func:`default_steps`)."""
    if not models:
        raise ValueError(NO_MODEL)
    for frame, model in models.items():
        needed = [*REPRODUCTION_SETTINGS, *(("n_samples", "demonstrations") if n_steps is None else ()),
                  *(("reference",) if len(model.settings.get("pos_dims", ())) == 6 else ())]
        missing = [k for k in needed if k not in model.settings]
        if missing:
            raise ValueError(f"the model of frame {frame!r} lacks the fit's settings {', '.join(missing)} (not "
                             "fitted by teach_app?): fit it again (Fit model on the page, or "
                             "`teach-app fit SESSION --out SESSION`)")


def default_start(session: Session) -> np.ndarray | None:
    """The start point ``(3,)`` (world, m) a reproduction has until one is given: the mean first
    position of the first frame's effector over the enabled demonstrations (None: there are none)."""
    if not session.enabled_demonstrations():
        return None
    try:
        effector = frame_effector(session, session_frames(session)[0])
    except ValueError:
        return None
    return mean_start(session, effector)


@dataclass
class Request:
    """What :func:`roll_out` needs, read from the session by :func:`prepare`.

    ``models``: frame -> fitted model (checked); ``poses``: frame -> ``(4, 4)`` world pose of its
    landmark now; ``start (3,)`` world, m; ``hand (4,)``: the effector's orientation (w, x, y, z)
    as the robot stands (an orientation model starts from the orientation it expects at
    ``start`` instead: :func:`~teach_app.model.start_state.expected_start`); ``q0``: joint
    name -> rad, where the IK starts; ``controller`` None: the model's default ("lqr" for a
    TP-HMM, else "extended"); ``n_steps`` None: :func:`default_steps`; ``region``: where the
    reproduction must stay (:func:`~teach_app.learning.landmark_models.demonstrated_region`;
    None: unbounded, for a script that wants the bare controller).
    """

    models: dict[str, FitResult]
    poses: dict[str, np.ndarray]
    start: np.ndarray
    hand: np.ndarray
    q0: dict[str, float]
    controller: str | None = None
    n_steps: int | None = None
    region: Region | None = None

    @property
    def effector(self) -> str:
        return reproduced_effector(self.models)


def reproduced_effector(models: Mapping[str, FitResult]) -> str:
    """The effector a reproduction moves: the one the first model was fitted on."""
    return str(next(iter(models.values())).settings["effector"])


def prepare(session: Session, rig: Rig, start: np.ndarray | None = None, *,
            models: Mapping[str, FitResult] | None = None, q_now: Mapping[str, float] | None = None,
            controller: str | None = None, n_steps: int | None = None) -> Request:
    """A reproduction of ``models`` (default the session's) on ``rig`` from ``start (3,)``
    (default :func:`default_start`) with the robot at ``q_now`` (default its ready pose).
    Raises ``ValueError`` saying what to do (no model, settings missing, no or a bad start)."""
    models = dict(stored_models(session) if models is None else models)
    check_models(models, n_steps=n_steps)
    if start is None:
        start = default_start(session)
        if start is None:
            raise ValueError("no start point: no enabled demonstration to start from; give one (--start X Y Z)")
    start = np.asarray(start, dtype=np.float64).reshape(-1)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"the start point must be 3 finite numbers (x, y, z in metres), got {start.tolist()}")
    if n_steps is not None:
        check_steps(n_steps)
    q0 = dict(rig.ready_q if q_now is None else q_now)
    effector = reproduced_effector(models)
    hand = matrix_to_quat(rig.fk(q0)[effector][:3, :3])
    poses = {f: frame_matrix(session, rig, f) for f in models}
    # Never run away, whatever the model and controller (a basic controller can diverge off a
    # model's states; landmarks moved past the demonstrations pull the frames apart).
    first = next(iter(models.values())).settings
    region = demonstrated_region(session, rig, effector, first["demonstrations"], poses, len(first["pos_dims"]),
                                 start=start)
    return Request(models, poses, start.copy(), hand, q0, controller, n_steps, region)


# -- 2. the rollout and its joint motion --------------------------------------------------------

def check_steps(n_steps: int) -> int:
    """``n_steps``, or ``ValueError`` when it is not 1 to :data:`MAX_REPRODUCTION_STEPS`."""
    if not 1 <= n_steps <= MAX_REPRODUCTION_STEPS:
        raise ValueError(f"the number of steps must be from 1 to {MAX_REPRODUCTION_STEPS}, got {n_steps}"
                         " (give a number of steps within that range)")
    return int(n_steps)


def default_steps(models: Mapping[str, FitResult]) -> int:
    """The most control steps of a reproduction that never comes to rest: :data:`BOUND_FACTOR`
    times the demonstrations' mean length (from the fit's settings "n_samples" and
    "demonstrations"), at most :data:`MAX_REPRODUCTION_STEPS`."""
    mean_len = np.mean([r.settings["n_samples"] / max(len(r.settings["demonstrations"]), 1) for r in models.values()])
    return min(max(int(round(BOUND_FACTOR * mean_len)), 1), MAX_REPRODUCTION_STEPS)


def reproducer(models: Mapping[str, FitResult], frames: Mapping[str, TaskFrame], controller: str | None = None,
               region: Region | None = None) -> Reproducer:
    """The :class:`~teach_app.model.Reproducer` of ``models`` with their landmarks at ``frames``:
    the frames' TP-HMM (:func:`~teach_app.learning.landmark_models.tp_model`) fused for them,
    kept inside ``region``, or the paper's fusion of one HMM per frame; ``controller`` None: the
    model's default."""
    first = next(iter(models.values())).settings
    model = tp_model(models) or {f: r.model() for f, r in models.items()}
    return Reproducer(model, pos_dims=first["pos_dims"], vel_dims=first["vel_dims"], dt=float(first["dt"]),
                      controller=controller, frames=dict(frames), region=region)


def roll_out(request: Request, rig: Rig) -> Played:
    """The reproduction of ``request`` with its joint motion by IK on ``rig`` (from
    ``request.q0``; the rig's warm start moves). Raises ``ValueError`` saying what is wrong."""
    models = request.models
    frames, base = task_frames(models, request.poses)
    rep = reproducer(models, frames, request.controller, request.region)
    # An orientation model starts with the orientation it expects at the start, not the hand's
    # (after a stroke that turned, the hand holds its end orientation: model/start_state.py).
    x0 = request.start if base is None else expected_start(rep, request.start)
    n_steps = check_steps(default_steps(models) if request.n_steps is None else request.n_steps)
    dt = float(next(iter(models.values())).settings["dt"])
    n = n_steps + 1
    joint_names = list(rig.joint_names)
    settings = {"controller": rep.controller, "frames": list(models), "dt": dt,
                "orientation": base is not None, "effector": request.effector,
                "landmarks": {f: matrix_to_pose(m).tolist() for f, m in request.poses.items()}}
    if rep.fused is not None or len(models) > 1:  # how landmark frames were fused
        settings["fusion"] = TP_HMM if rep.fused is not None else PER_FRAME
    if request.n_steps is None:  # until it rests, at most n_steps
        settings["max_steps"] = n_steps
    item = Played("", np.arange(n) * dt, np.zeros((n, len(x0))), None, np.zeros((n, len(joint_names))),
                  np.zeros(n, bool), np.zeros(n), np.zeros(n), joint_names, x0, rep, settings=settings, base=base)
    if rep.fused is None and len(models) > 1:  # the paper's fusion: held to the surest frame's end
        item.goal = per_frame_goal(models, frames)
    item.roll_out()
    item.solve(rig, 0, item.n, request.q0)
    return item


@dataclass(eq=False)  # identity: the arrays have no truth value to compare
class Played:
    """One reproduction with its joint motion (the page's ``/reproductions/<i>``).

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
    goal: tuple[str, np.ndarray] | None = None  # one HMM per frame: (frame, world position) it should end at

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

    def roll_out(self) -> None:
        """``x`` and ``h`` from ``x0`` with the pushes so far (the past before a push does not
        change; the forward variable keeps its history). Needs the ``reproducer``.

        With ``settings["max_steps"]`` it lasts until the motion rests at the learned end after
        the last push (:func:`~teach_app.model.arrival.reproduce_until_rest`; ``settings``
        ``"at_rest"`` and ``"arrival"`` say how it ended), so its length may change: what was
        solved before the new end is kept, the rest is to solve. Else ``n - 1`` steps."""
        if self.reproducer is None:
            raise ValueError(f"{self.name or 'this reproduction'} was stored without its model: it cannot be "
                             "rolled out again")
        bound = self.settings.get("max_steps")
        if bound is None:
            out = self.reproducer.rollout(self.x0, self.n - 1, perturb=self.perturb or None)
        else:
            last = max(self.perturb, default=0)
            arrival = reproduce_until_rest(self.reproducer, self.x0, int(max(bound, last + 1)),
                                           perturb=self.perturb or None, min_steps=last)
            out = arrival.rollout
            self.settings.update(at_rest=bool(arrival.at_rest), arrival=arrival.message)
            self._resize(len(out.x))
        self.x, self.h = out.x, out.h
        self._judge(out)

    def _judge(self, out: Any) -> None:
        """The guard's verdict on the rollout (:mod:`teach_app.model.guard`) in ``settings``:
        ``message`` (a sentence or None), ``stop_step`` and ``failed`` (it stopped, or missed
        the goal: more than a note that the frames disagree about a layout)."""
        note = None if self.reproducer.fused is None else self.reproducer.fused.note
        message, failed = judge(out.x[-1, :3], out.message, note, self.goal)
        self.settings.update(message=message, stop_step=out.stop_step, failed=failed)

    @property
    def problem(self) -> str | None:
        """Why this reproduction does not do its task, for the user (None when it does): the
        guard stopped it or it missed the goal (``settings["message"]``), or the IK of the
        solved steps misses the reproduced positions by more than :data:`IK_TOLERANCE`."""
        parts = [str(self.settings["message"])] if self.settings.get("failed") else []
        solved = self.ik_error[self.q_valid]
        if solved.size and solved.max() > IK_TOLERANCE:
            k = int(np.flatnonzero(self.q_valid)[np.argmax(solved)])
            parts.append(f"the robot cannot follow it: the IK misses the reproduced positions by up to "
                         f"{1000 * solved.max():.1f} mm (at {self.t[k]:.2f} s; more than "
                         f"{1000 * IK_TOLERANCE:.0f} mm), beyond the arm's reach")
        return "; ".join(parts) or None

    def _resize(self, n: int) -> None:
        """``n`` steps: the joint motion solved so far kept where it still applies."""
        if n == self.n:
            return
        keep = min(n, self.n)
        dt = float(self.settings.get("dt", self.t[1] - self.t[0] if self.n > 1 else 0.01))

        def grow(a: np.ndarray) -> np.ndarray:
            return np.concatenate([a[:keep], np.zeros((n - keep,) + a.shape[1:], a.dtype)])

        self.q, self.q_valid = grow(self.q), grow(self.q_valid)
        self.ik_error, self.ik_angle_error = grow(self.ik_error), grow(self.ik_angle_error)
        self.t = np.arange(n) * dt

    def push(self, k: int, position: np.ndarray) -> None:
        """Move the hand to ``position (3,)`` (world, m) at step ``k`` and roll out again from
        there (a push moves the hand, not its orientation); joint angles from ``k`` on are stale."""
        shift = np.zeros(self.x.shape[1])
        shift[:3] = np.asarray(position, dtype=float) - self.x[k, :3]
        self.perturb[k] = self.perturb.get(k, 0.0) + shift
        self.roll_out()
        self.q_valid[k:] = False
        self.settings["pushes"] = len(self.perturb)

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

    def solve(self, rig: Rig, k0: int, k1: int, q0: Mapping[str, float] | None = None) -> None:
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


# -- 3. kept in the session: teach_app.learning.keeping (its names here too, for this module's callers)

from teach_app.learning.keeping import dmp_positions, keep, reproduction_name, stored_items, update_stored  # noqa: E402
