"""IK rigs and FK of the robots in ``robots/<name>/`` (placo), in the rig's world frame::

    rig = load_rig("wam")
    poses = rig.fk(rig.ready_q)                      # {"racket": (4, 4)}
    target = poses["racket"].copy(); target[2, 3] += 0.05
    result = rig.solve({"racket": target})           # warm-starts from the last solution
    result.q["j4"], result.errors["racket"]          # rad, metres

The world frame is the scene's floor (see the robot's rig.toml): the WAM's base_link sits on
its pedestal at z = 0.75 m, HOAP-3's base_link is the floor below its hips. ``fk``, ``solve``,
``landmarks`` and ``props`` all use it. Joints are always mapped by name (placo's internal
order differs from yourdfpy's); ``joint_names`` is the order sessions store.
"""

from __future__ import annotations

import copy
import math
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import placo

from teach_app.resources import ROBOTS_DIR
from teach_app.robot.config import (Companion, EffectorSpec, Landmark, Prop, RigConfig, RigConfigError,
                                  load_rig_config)

__all__ = ["IKResult", "Rig", "load_rig", "Landmark", "Prop", "Companion", "EffectorSpec", "RigConfigError"]

# Task weights (soft tasks: a target that cannot be met is approached as closely as the
# weights allow, never an infeasible QP). Metres and radians are weighted alike, so a missed
# normal trades about 1 cm of position per 0.1 rad.
POSITION_WEIGHT = 1.0
NORMAL_WEIGHT = 0.3
ORIENTATION_WEIGHT = 0.3
# Damping of each QP step: small enough not to bias converged solutions, large enough to
# keep steps bounded near singularities and at unreachable targets.
REGULARIZATION = 1e-3
# Restarts (on request) stop once the summed error is below this (m + weighted rad).
RESTART_TOLERANCE = 1e-4
N_SEEDS = 16
#: Seeds tried by default (``restarts=None``) when the warm start misses: with them 200 of 200
#: random reachable targets are met within 1 mm from wherever the arm is (``teach-app bench ik``).
DEFAULT_RESTARTS = 8
ESCAPE_GAIN = 1e-3
# A far target is approached in steps of at most this much per QP iteration (m, rad): one
# linearised step towards a target 1 m away overshoots into the joint limits, and an
# antiparallel normal is a saddle of the axis-align task.
MAX_STEP = 0.05
MAX_TURN = 0.25


def _step_toward(current: np.ndarray, goal: np.ndarray, max_step: float) -> tuple[np.ndarray, bool]:
    """The point at most ``max_step`` from ``current`` towards ``goal``; True when it is ``goal``."""
    d = goal - current
    n = float(np.linalg.norm(d))
    if n <= max_step:
        return goal, True
    return current + d * (max_step / n), False


def _turn_toward(current: np.ndarray, goal: np.ndarray, max_angle: float) -> tuple[np.ndarray, bool]:
    """Unit vector at most ``max_angle`` (rad) from ``current`` towards unit ``goal``."""
    cos = float(np.clip(np.dot(current, goal), -1.0, 1.0))
    angle = float(np.arccos(cos))
    if angle <= max_angle:
        return goal, True
    axis = np.cross(current, goal)
    if np.linalg.norm(axis) < 1e-9:  # antiparallel: any perpendicular axis will do
        axis = np.cross(current, [1.0, 0.0, 0.0] if abs(current[0]) < 0.9 else [0.0, 1.0, 0.0])
    axis /= np.linalg.norm(axis)
    # Rodrigues, for a rotation about an axis perpendicular to ``current``.
    return current * np.cos(max_angle) + np.cross(axis, current) * np.sin(max_angle), False


@dataclass
class IKResult:
    """Outcome of :meth:`Rig.solve`.

    ``q``: joint name -> rad (all actuated joints, within limits); ``errors``: effector ->
    position error in metres (targeted effectors only); ``angle_errors``: effector -> rad
    (normal angle in "normal" mode, rotation angle in "pose" mode, 0 for position targets);
    ``poses``: effector -> (4, 4) reached world pose (every effector); ``iterations``: QP steps.
    """

    q: dict[str, float]
    errors: dict[str, float]
    angle_errors: dict[str, float]
    poses: dict[str, np.ndarray]
    iterations: int

    @property
    def max_error(self) -> float:
        """Largest position error (m) over the targeted effectors (0 when none)."""
        return max(self.errors.values(), default=0.0)


class _Effector:
    """The placo tasks of one effector; only those its current target needs are in the solver.

    placo frees a task on ``remove_task``, so a task is created again when it is needed again
    (only when an effector's mode changes, not on every solve).
    """

    def __init__(self, spec: EffectorSpec) -> None:
        self.spec = spec
        self.tasks: dict[str, object] = {}

    def _create(self, solver: placo.KinematicsSolver, kind: str) -> object:
        spec = self.spec
        if kind == "position":
            task = solver.add_position_task(spec.frame, np.zeros(3))
            task.configure(f"{spec.name}_position", "soft", POSITION_WEIGHT)
        elif kind == "normal":
            task = solver.add_axisalign_task(spec.frame, spec.normal, spec.normal)
            task.configure(f"{spec.name}_normal", "soft", NORMAL_WEIGHT)
        else:
            task = solver.add_orientation_task(spec.frame, np.eye(3))
            task.configure(f"{spec.name}_orientation", "soft", ORIENTATION_WEIGHT)
        return task

    def use(self, solver: placo.KinematicsSolver, kinds: set[str]) -> None:
        """Make ``kinds`` (a subset of position/normal/orientation) exactly the active tasks."""
        for kind in list(self.tasks):
            if kind not in kinds:
                solver.remove_task(self.tasks.pop(kind))
        for kind in sorted(kinds):  # a fixed task order: the same targets give the same bits
            if kind not in self.tasks:
                self.tasks[kind] = self._create(solver, kind)


class Rig:
    """A robot's IK rig and FK: one placo model for IK (keeps the last solution as warm start)
    and one for FK, each behind its own lock, so any thread may call :meth:`fk` and :meth:`solve`.

    Build with :func:`load_rig`. Attributes: ``name``, ``effectors`` (effector names), ``joint_names``
    (actuated joints, session order), ``ready_q`` and ``joint_limits`` (name -> rad / (lo, hi)),
    ``urdf_path``, ``base_pose`` (4, 4) of base_link in the world, ``landmarks``
    (name -> :class:`Landmark`), ``props`` (list of :class:`Prop`), ``companions``
    (name -> :class:`Companion`, e.g. Robota for HOAP-3), ``effector_specs`` (name -> spec).
    """

    def __init__(self, config: RigConfig, *, max_iterations: int = 50, tolerance: float = 1e-9) -> None:
        config = copy.deepcopy(config)
        self.name = config.name
        self.urdf_path: Path = config.urdf_path
        self.base_pose = config.base_pose
        self.joint_names: list[str] = list(config.joint_names)
        self.joint_limits: dict[str, tuple[float, float]] = dict(config.joint_limits)
        self.ready_q: dict[str, float] = dict(config.ready_q)
        self.effector_specs: dict[str, EffectorSpec] = dict(config.effectors)
        self.effectors: list[str] = list(config.effectors)
        self.landmarks: dict[str, Landmark] = config.landmarks
        self.props: list[Prop] = config.props
        self.companions: dict[str, Companion] = config.companions
        self.world = config.world
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self._lo = np.array([self.joint_limits[j][0] for j in self.joint_names])
        self._hi = np.array([self.joint_limits[j][1] for j in self.joint_names])
        self._ready = np.array([self.ready_q[j] for j in self.joint_names])
        self._index = {j: i for i, j in enumerate(self.joint_names)}
        # Fixed restart seeds (reproducible results), kept off the limits where the QP sticks.
        margin = 0.1 * (self._hi - self._lo)
        rng = np.random.default_rng(0)
        self._seeds = rng.uniform(self._lo + margin, self._hi - margin, size=(N_SEEDS, len(self.joint_names)))

        self._ik_lock = threading.Lock()
        self._ik_robot, self._ik_idx = self._make_robot()
        self._solver = placo.KinematicsSolver(self._ik_robot)
        self._solver.mask_fbase(True)  # fixed base: without it the base drifts
        self._solver.enable_joint_limits(True)
        self._solver.enable_velocity_limits(False)
        self._solver.add_regularization_task(REGULARIZATION)
        self._tasks = {name: _Effector(spec) for name, spec in self.effector_specs.items()}
        self._fk_lock = threading.Lock()
        self._fk_robot, self._fk_idx = self._make_robot()
        self._ik_robot.state.q[self._ik_idx] = self._ready
        self._ik_robot.update_kinematics()
        self._missed: dict[str, np.ndarray] | None = None  # targets the last solve could not reach
        self._frames = {name: spec.frame for name, spec in self.effector_specs.items()}

    def _make_robot(self) -> tuple[placo.RobotWrapper, np.ndarray]:
        robot = placo.RobotWrapper(str(self.urdf_path), placo.Flags.ignore_collisions)
        robot.set_T_world_fbase(self.base_pose)
        idx = np.array([robot.get_joint_offset(j) for j in self.joint_names], dtype=int)
        return robot, idx

    # ---- joint vectors -------------------------------------------------------------------

    def q_array(self, q: Mapping[str, float] | None = None, *, base: np.ndarray | None = None) -> np.ndarray:
        """``(n_joints,)`` in :attr:`joint_names` order; joints missing from ``q`` take ``base``
        (default the ready pose). Raises ``ValueError`` on an unknown joint name."""
        out = np.array(self._ready if base is None else base, dtype=float)
        if q:
            for name, value in q.items():
                i = self._index.get(name)
                if i is None:
                    raise ValueError(f"{self.name} has no joint {name!r}; its joints are {self.joint_names}")
                out[i] = float(value)
        return out

    def q_dict(self, values: Iterable[float]) -> dict[str, float]:
        """``{joint name: rad}`` from values in :attr:`joint_names` order."""
        return {j: float(v) for j, v in zip(self.joint_names, values, strict=True)}

    @property
    def q(self) -> dict[str, float]:
        """The current IK state (the last solution, the warm start of the next solve)."""
        with self._ik_lock:
            return self.q_dict(self._ik_robot.state.q[self._ik_idx])

    def reset(self, q: Mapping[str, float] | None = None) -> None:
        """Set the IK warm start to ``q`` (missing joints: ready pose), clipped to the limits."""
        values = np.clip(self.q_array(q), self._lo, self._hi)
        with self._ik_lock:
            self._ik_robot.state.q[self._ik_idx] = values
            self._ik_robot.update_kinematics()
            self._missed = None

    # ---- forward kinematics --------------------------------------------------------------

    def fk(self, q: Mapping[str, float] | None = None, frames: Iterable[str] = ()) -> dict[str, np.ndarray]:
        """World poses ``(4, 4)`` of every effector (and of the extra URDF ``frames``) at ``q``.

        ``q`` None: the current IK state; joints missing from ``q`` take the current IK state.
        """
        with self._ik_lock:
            current = self._ik_robot.state.q[self._ik_idx].copy()
        values = self.q_array(q, base=current) if q is not None else current
        with self._fk_lock:
            robot = self._fk_robot
            robot.state.q[self._fk_idx] = values
            robot.update_kinematics()
            out = {name: robot.get_T_world_frame(frame) for name, frame in self._frames.items()}
            for frame in frames:
                try:
                    out[frame] = robot.get_T_world_frame(frame)
                except Exception:  # placo raises a bare RuntimeError on an unknown frame
                    raise ValueError(f"{self.name} has no frame {frame!r}; see {self.urdf_path}") from None
        return out

    # ---- inverse kinematics --------------------------------------------------------------

    def _check_target(self, name: str, target: object) -> np.ndarray:
        if name not in self._tasks:
            raise ValueError(f"{self.name} has no effector {name!r}; its effectors are {self.effectors}")
        arr = np.asarray(target, dtype=float)
        if arr.shape not in ((3,), (4, 4)) or not np.all(np.isfinite(arr)):
            raise ValueError(f"target of {name!r} must be a finite (3,) position or (4, 4) pose, got shape {arr.shape}")
        return arr

    def _iterate(self, goals: dict[str, np.ndarray], modes: dict[str, str], n_iter: int) -> int:
        """Run up to ``n_iter`` QP steps (lock held); returns the number run.

        A goal within one step (the gizmo case) is handed to the QP as it is. A far goal is
        approached through intermediate targets at most ``step`` away, a trust region that
        halves when the error grows; the best configuration seen is kept, so an unreachable
        target ends at the closest pose found instead of oscillating about the stretched arm.
        """
        robot, solver = self._ik_robot, self._solver
        far = []
        for name, goal in goals.items():
            effector = self._tasks[name]
            T = robot.get_T_world_frame(effector.spec.frame)
            position = goal if goal.shape == (3,) else goal[:3, 3]
            axis = goal[:3, :3] @ effector.spec.normal if "normal" in effector.tasks else None
            near = np.linalg.norm(position - T[:3, 3]) <= MAX_STEP
            if axis is not None:
                near = near and np.dot(axis, T[:3, :3] @ effector.spec.normal) >= np.cos(MAX_TURN)
            if not near:
                far.append((effector, position, axis))
        step, best_cost, last_cost, best_q = 1.0, np.inf, np.inf, None
        begin = robot.state.q[self._ik_idx].copy()
        done = 0
        for done in range(1, n_iter + 1):
            robot.update_kinematics()
            if far:  # the gizmo case (small steps) never gets here
                cost = self._cost(goals, modes)
                if cost < best_cost:
                    best_cost, best_q = cost, robot.state.q[self._ik_idx].copy()
                step = min(1.0, step * 1.5) if cost < last_cost else max(0.05, step * 0.5)
                last_cost = cost
                remaining = []
                for effector, position, axis in far:
                    T = robot.get_T_world_frame(effector.spec.frame)
                    target, reached = _step_toward(T[:3, 3], position, MAX_STEP * step)
                    effector.tasks["position"].target_world = target
                    if axis is not None:
                        turned, aligned = _turn_toward(T[:3, :3] @ effector.spec.normal, axis, MAX_TURN * step)
                        effector.tasks["normal"].targetAxis_world = turned
                        reached = reached and aligned
                    if not reached:
                        remaining.append((effector, position, axis))
                far = remaining
            try:
                dq = solver.solve(True)
            except RuntimeError:
                # placo's QP can fail (a NaN solution) at a degenerate configuration, e.g. a
                # restart seed at a singularity: this attempt ends where it began, best effort.
                robot.state.q[self._ik_idx] = begin
                robot.update_kinematics()
                break
            if not far and np.abs(dq).max() < self.tolerance:
                break
        if far and best_q is not None:
            robot.update_kinematics()
            if self._cost(goals, modes) > best_cost:
                robot.state.q[self._ik_idx] = best_q
                robot.update_kinematics()
            for effector, position, axis in far:  # leave the real goals set for the next solve
                effector.tasks["position"].target_world = position
                if axis is not None:
                    effector.tasks["normal"].targetAxis_world = axis
        return done

    def solve(self, targets: Mapping[str, np.ndarray], q0: Mapping[str, float] | None = None, *,
              mode: str | Mapping[str, str] | None = None, iterations: int | None = None,
              restarts: int | None = None) -> IKResult:
        """Joint angles that bring each effector to its target, from ``q0`` or the last solution.

        ``targets``: effector -> ``(3,)`` world position or ``(4, 4)`` world pose; effectors not
        named are left free. A pose target uses the effector's rig mode (WAM racket: position +
        face normal), or ``mode`` ("position", "normal", "pose"; one for all or per effector).
        Best effort: an unreachable target gives the closest reachable pose and a non-zero
        error, never an exception. Joint limits hold exactly. Raises ``ValueError`` only for
        bad input (unknown effector or joint, wrong shape, NaN).

        ``iterations``: QP steps per attempt (default ``max_iterations``; a gizmo step converges
        in a few). A result that misses by more than 0.1 mm is retried once from halfway to the
        ready pose (this frees an arm caught straight at a joint limit). ``restarts``: then try up
        to this many fixed seed configurations (a far jump lands in another branch of the arm).
        The default (None) tries :data:`DEFAULT_RESTARTS` seeds, except when the previous solve
        missed its target after its seeds too and every target is now within 5 cm of that one:
        a drag (or a reproduction) running on beyond the reach then costs what the warm start
        costs, not nine attempts per update. A converged warm start (every step of a drag in
        reach) never restarts. A retry replaces the result only if it is at least 1 mm better,
        so a dragged arm does not hop between branches.
        """
        checked = {name: self._check_target(name, t) for name, t in targets.items()}
        modes = {name: (mode.get(name) if isinstance(mode, Mapping) else mode) or self.effector_specs[name].mode
                 for name in checked}
        for name, m in modes.items():
            if m not in ("position", "normal", "pose"):
                raise ValueError(f"mode of {name!r} must be 'position', 'normal' or 'pose', not {m!r}")
        start = None if q0 is None else np.clip(self.q_array(q0), self._lo, self._hi)
        n_iter = self.max_iterations if iterations is None else int(iterations)
        with self._ik_lock:
            robot, solver = self._ik_robot, self._solver
            if start is not None:
                robot.state.q[self._ik_idx] = start
            for name, effector in self._tasks.items():
                target = checked.get(name)
                m = "position" if target is None or target.shape == (3,) else modes[name]
                kinds = set() if target is None else {"position"} | ({"normal"} if m == "normal" else set()) | (
                    {"orientation"} if m == "pose" else set())
                effector.use(solver, kinds)
                if target is None:
                    continue
                tasks = effector.tasks
                tasks["position"].target_world = target if target.shape == (3,) else target[:3, 3]
                if m == "normal":
                    tasks["normal"].targetAxis_world = target[:3, :3] @ effector.spec.normal
                elif m == "pose":
                    tasks["orientation"].R_world_frame = target[:3, :3]
            done = self._iterate(checked, modes, n_iter) if checked else 0
            best_q = self._clipped_q()
            best = self._measure(checked, modes)
            attempts: list[np.ndarray] = []
            if best[0] > RESTART_TOLERANCE:
                # A miss may be a trap, not the reach: HOAP-3's elbow stops at +1 deg, just past
                # straight, where the gradient to re-bend vanishes. Retry once from halfway to
                # the ready pose; then from fixed seeds (a far jump lands in another branch).
                n_seeds = restarts
                if n_seeds is None:
                    n_seeds = 0 if self._beyond_reach(checked) else DEFAULT_RESTARTS
                attempts = [best_q + 0.5 * (self._ready - best_q), *self._seeds[:n_seeds]]
            for seed in attempts:
                robot.state.q[self._ik_idx] = seed
                done += self._iterate(checked, modes, n_iter)
                q, measured = self._clipped_q(), self._measure(checked, modes)
                # Only a clear gain (1 mm) is worth leaving the current branch for.
                if measured[0] < best[0] - ESCAPE_GAIN:
                    best_q, best = q, measured
                if best[0] <= RESTART_TOLERANCE:
                    break
            if attempts:
                robot.state.q[self._ik_idx] = best_q
                robot.update_kinematics()
            self._missed = ({name: self._position(t) for name, t in checked.items()}
                            if best[0] > RESTART_TOLERANCE and checked else None)
        _, poses, errors, angle_errors = best
        return IKResult(self.q_dict(best_q), errors, angle_errors, poses, done)

    @staticmethod
    def _position(target: np.ndarray) -> np.ndarray:
        return target if target.shape == (3,) else target[:3, 3]

    def _beyond_reach(self, targets: dict[str, np.ndarray]) -> bool:
        """True when the last solve missed (seeds and all) targets of the same effectors,
        each within :data:`MAX_STEP` of its target now (lock held)."""
        missed = self._missed
        return missed is not None and missed.keys() == targets.keys() and all(
            np.linalg.norm(self._position(t) - missed[name]) <= MAX_STEP for name, t in targets.items())

    def _clipped_q(self) -> np.ndarray:
        """The IK state clipped to the limits (the QP keeps them only up to its tolerance)."""
        robot = self._ik_robot
        # placo replaces state.q on every step, so never keep a view across steps.
        q = np.clip(robot.state.q[self._ik_idx], self._lo, self._hi)
        robot.state.q[self._ik_idx] = q
        robot.update_kinematics()
        return q

    def _cost(self, goals: dict[str, np.ndarray], modes: dict[str, str]) -> float:
        return self._measure(goals, modes)[0]

    def _measure(self, goals: dict[str, np.ndarray], modes: dict[str, str]
                 ) -> tuple[float, dict[str, np.ndarray], dict[str, float], dict[str, float]]:
        """(cost, every effector's pose, position errors, angle errors) of the IK state."""
        poses = {name: self._ik_robot.get_T_world_frame(frame) for name, frame in self._frames.items()}
        errors, angles = self._errors(goals, modes, poses)
        return sum(errors.values()) + NORMAL_WEIGHT * sum(angles.values()), poses, errors, angles

    def _errors(self, goals: dict[str, np.ndarray], modes: dict[str, str],
                poses: dict[str, np.ndarray]) -> tuple[dict[str, float], dict[str, float]]:
        """Position error (m) and angle error (rad) of each targeted effector."""
        errors, angle_errors = {}, {}
        for name, target in goals.items():
            reached = poses[name]
            d = reached[:3, 3] - (target if target.shape == (3,) else target[:3, 3])
            errors[name] = math.sqrt(float(d @ d))
            mode = "position" if target.shape == (3,) else modes[name]
            if mode == "normal":
                n = self.effector_specs[name].normal
                cos = float((reached[:3, :3] @ n) @ (target[:3, :3] @ n))
            elif mode == "pose":
                cos = (float(np.sum(target[:3, :3] * reached[:3, :3])) - 1.0) / 2.0
            else:
                cos = 1.0
            angle_errors[name] = math.acos(min(1.0, max(-1.0, cos)))
        return errors, angle_errors


def load_rig(name: str, robots_dir: Path = ROBOTS_DIR, **solver_options: float) -> Rig:
    """A new :class:`Rig` for ``robots_dir/<name>/`` ("wam", "hoap3"; "robota" loads with no
    effectors). The rig.toml is parsed once per process; each call builds its own placo models
    (a few ms) so independent users do not share warm starts. ``solver_options``:
    ``max_iterations`` (default 50 QP steps per solve), ``tolerance`` (stop when no joint
    moves more than this, rad; default 1e-9).
    """
    return Rig(load_rig_config(name, Path(robots_dir)), **solver_options)
