"""``robots/<name>/rig.toml``: effectors, ready pose, scene props, landmarks, companions.

Everything here is plain data (dataclasses of numpy arrays) so the server can draw a scene with
viser primitives without knowing the file. All poses are ``(4, 4)`` transforms in the rig's
world frame (the floor under the robot, z up; see each rig.toml). In the file a pose is written
``xyz = [x, y, z]`` (metres) and ``rpy_deg = [roll, pitch, yaw]`` (degrees, fixed axes x-y-z as in
URDF).
"""

from __future__ import annotations

import functools
import math
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from teach_app.model.selection import CRITERIA, DEFAULT_CRITERION
from teach_app.resources import ROBOTS_DIR, require
from teach_app.session.fusion import FUSIONS, TP_HMM

EffectorMode = Literal["position", "normal", "pose"]
EFFECTOR_MODES = ("position", "normal", "pose")
PROP_KINDS = ("box", "cylinder", "sphere")


class RigConfigError(ValueError):
    """A rig.toml or its URDF is missing or malformed; the message says what to fix."""


def pose_matrix(xyz: Any = (0.0, 0.0, 0.0), rpy: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
    """``(4, 4)`` transform from a translation (m) and URDF roll-pitch-yaw (rad): R = Rz Ry Rx."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


@dataclass(frozen=True)
class EffectorSpec:
    """An IK effector: a URDF ``frame`` and how a ``(4, 4)`` target constrains it.

    ``mode``: "position" (orientation ignored), "normal" (position + ``normal`` axis of the
    frame aligned with the same axis of the target, roll about it free) or "pose" (full 6-D).
    A ``(3,)`` target is always position-only.
    """

    name: str
    frame: str
    mode: EffectorMode = "position"
    normal: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))


@dataclass(frozen=True)
class Prop:
    """A scene primitive. ``kind`` box: ``size`` (3,) full extents; cylinder: ``radius`` and
    ``length`` along the local z axis; sphere: ``radius``. ``pose`` (4, 4) is the shape's centre
    in the world; ``color`` (3,) RGB in 0..1. A prop with a ``landmark`` (the ball on its stick,
    the plate) moves rigidly with that landmark: drawn at ``new @ inv(default) @ pose``."""

    name: str
    kind: Literal["box", "cylinder", "sphere"]
    pose: np.ndarray
    color: tuple[float, float, float]
    size: tuple[float, float, float] | None = None
    radius: float | None = None
    length: float | None = None
    landmark: str | None = None


@dataclass(frozen=True)
class Companion:
    """A passive robot drawn in the scene (e.g. Robota): its URDF and base ``pose`` (4, 4)."""

    name: str
    urdf_path: Path
    pose: np.ndarray


@dataclass(frozen=True)
class Landmark:
    """A landmark: default ``pose`` (4, 4) in the world and the ``effector`` it constrains.

    A landmark on a companion (Robota's mouth) names it in ``companion`` and keeps ``offset``,
    the (4, 4) pose of the landmark in the companion's base frame, so
    ``companion pose = landmark pose @ inv(offset)`` when the landmark is moved.
    """

    name: str
    pose: np.ndarray
    effector: str
    companion: str | None = None
    offset: np.ndarray | None = None


#: ``[learning] states`` words: "auto" is the app's default criterion
#: (:data:`teach_app.model.selection.DEFAULT_CRITERION`), the others are criteria by name ("bic"
#: is the paper's plain BIC).
AUTO_STATES = "auto"


@dataclass(frozen=True)
class LearningDefaults:
    """How a robot's demonstrations are learned unless the person says otherwise (the page's
    Model panel on a session without models, and ``teach-app fit`` without flags): the
    ``[learning]`` table of rig.toml.

    ``orientation``: also learn the effector's orientation (the WAM's racket face);
    ``n_states``: a fixed number of states K, or None to choose K by ``criterion`` (a name of
    :data:`teach_app.model.selection.CRITERIA`; rig.toml's ``states = "auto"`` is the default
    criterion, ``states = "bic"`` the paper's BIC); ``fusion``: how two or more landmark frames
    are learned, ``"tp-hmm"`` (one task-parameterized HMM) or ``"per-frame"`` (the paper's one
    HMM per frame) (docs/landmarks.md).
    """

    orientation: bool = False
    n_states: int | None = None
    criterion: str = DEFAULT_CRITERION
    fusion: str = TP_HMM

    @property
    def by_bic(self) -> bool:
        """K is chosen automatically (by ``criterion``, BIC or another), not fixed."""
        return self.n_states is None


def _learning(table: Any, where: str) -> LearningDefaults:
    words = ", ".join(f'"{w}"' for w in (AUTO_STATES, *CRITERIA))
    fusions = " or ".join(f'"{f}"' for f in FUSIONS)
    if not isinstance(table, dict) or set(table) - {"orientation", "states", "fusion"}:
        raise RigConfigError(f"{where}: [learning] takes orientation = true/false, states = {words} "
                             f"or a number of states, and fusion = {fusions}")
    orientation = table.get("orientation", False)
    states = table.get("states", AUTO_STATES)
    fusion = table.get("fusion", TP_HMM)
    if not isinstance(orientation, bool):
        raise RigConfigError(f"{where}: learning.orientation must be true or false, not {orientation!r}")
    if fusion not in FUSIONS:
        raise RigConfigError(f"{where}: learning.fusion must be {fusions} (one task-parameterized HMM, or the "
                             f"paper's one HMM per landmark frame), not {fusion!r}")
    if isinstance(states, str):
        if states != AUTO_STATES and states not in CRITERIA:
            raise RigConfigError(f"{where}: learning.states must be {words} (K chosen: \"auto\" by the app's "
                                 f"default criterion {DEFAULT_CRITERION!r}, \"bic\" by the paper's BIC) or a number "
                                 f"of states >= 1, not {states!r}")
        return LearningDefaults(orientation, None, DEFAULT_CRITERION if states == AUTO_STATES else states,
                                fusion)
    if isinstance(states, bool) or not isinstance(states, int) or states < 1:
        raise RigConfigError(f"{where}: learning.states must be {words} or a whole number of states >= 1, "
                             f"not {states!r}")
    return LearningDefaults(orientation, int(states), fusion=fusion)


@dataclass(frozen=True)
class RigConfig:
    """The parsed rig.toml of one robot (see the module docstring for frames and units)."""

    name: str
    urdf_path: Path
    base_pose: np.ndarray
    joint_names: list[str]
    joint_limits: dict[str, tuple[float, float]]
    ready_q: dict[str, float]
    effectors: dict[str, EffectorSpec]
    props: list[Prop]
    landmarks: dict[str, Landmark]
    companions: dict[str, Companion]
    world: str = ""
    learning: LearningDefaults = field(default_factory=LearningDefaults)


def _pose(table: dict[str, Any], where: str) -> np.ndarray:
    try:
        xyz = [float(v) for v in table.get("xyz", (0.0, 0.0, 0.0))]
        rpy = [math.radians(float(v)) for v in table.get("rpy_deg", (0.0, 0.0, 0.0))]
    except (TypeError, ValueError) as exc:
        raise RigConfigError(f"{where}: xyz and rpy_deg must be lists of 3 numbers ({exc})") from None
    if len(xyz) != 3 or len(rpy) != 3:
        raise RigConfigError(f"{where}: xyz and rpy_deg must have 3 numbers each")
    return pose_matrix(xyz, rpy)


def urdf_revolute_joints(urdf_path: Path) -> tuple[list[str], dict[str, tuple[float, float]]]:
    """Revolute joints of a URDF in file order, and their ``(lower, upper)`` limits in rad."""
    try:
        root = ET.parse(urdf_path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RigConfigError(f"cannot read URDF {urdf_path}: {exc}; run python -m teach_app.robot.urdf_gen") from None
    names, limits = [], {}
    for joint in root.iter("joint"):
        if joint.get("type") == "revolute":
            limit = joint.find("limit")
            names.append(joint.get("name"))
            limits[joint.get("name")] = (float(limit.get("lower")), float(limit.get("upper")))
    return names, limits


def _urdf_frame(urdf_path: Path, frame: str) -> np.ndarray:
    """Pose (4, 4) of a link of a fixed-joint URDF in its root frame."""
    root = ET.parse(urdf_path).getroot()
    parents = {j.find("child").get("link"): j for j in root.iter("joint")}
    T = np.eye(4)
    link = frame
    if link not in {l.get("name") for l in root.iter("link")}:
        raise RigConfigError(f"{urdf_path} has no frame {frame!r}")
    while link in parents:
        joint = parents[link]
        if joint.get("type") != "fixed":
            raise RigConfigError(f"companion frame {frame!r} must hang on fixed joints only")
        origin = joint.find("origin")
        xyz = [float(v) for v in origin.get("xyz", "0 0 0").split()]
        rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
        T = pose_matrix(xyz, rpy) @ T
        link = joint.find("parent").get("link")
    return T


def _prop(table: dict[str, Any], i: int) -> Prop:
    name = str(table.get("name", f"prop{i}"))
    kind = table.get("kind")
    where = f"props[{i}] ({name})"
    if kind not in PROP_KINDS:
        raise RigConfigError(f"{where}: kind must be one of {PROP_KINDS}, not {kind!r}")
    color = tuple(float(c) for c in table.get("color", (0.6, 0.6, 0.6)))
    size = tuple(float(s) for s in table["size"]) if kind == "box" else None
    radius = float(table["radius"]) if kind in ("cylinder", "sphere") else None
    length = float(table["length"]) if kind == "cylinder" else None
    landmark = table.get("landmark")
    return Prop(name, kind, _pose(table, where), color, size, radius, length,  # type: ignore[arg-type]
                None if landmark is None else str(landmark))


@functools.lru_cache(maxsize=None)
def load_rig_config(name: str, robots_dir: Path = ROBOTS_DIR) -> RigConfig:
    """Parse ``robots_dir/<name>/rig.toml`` (cached: treat the result as read-only)."""
    folder = Path(robots_dir) / name
    path = folder / "rig.toml"
    if not path.is_file():
        known = sorted(p.parent.name for p in Path(robots_dir).glob("*/rig.toml"))
        if not known or folder.is_dir():  # The installation lacks its robots (or this one's rig.toml).
            require(path)
        raise RigConfigError(f"no rig {name!r}: {path} does not exist; choose one of {known}")
    with path.open("rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise RigConfigError(f"{path}: {exc}") from None
    urdf_path = (folder / data.get("urdf", "robot.urdf")).resolve()
    joint_names, joint_limits = urdf_revolute_joints(require(urdf_path))
    ready = {str(k): float(v) for k, v in data.get("ready", {}).items()}
    unknown = set(ready) - set(joint_names)
    if unknown:
        raise RigConfigError(f"{path}: [ready] names joints {sorted(unknown)} that {urdf_path.name} lacks")
    ready_q = {j: float(np.clip(ready.get(j, 0.0), *joint_limits[j])) for j in joint_names}
    effectors = {}
    for ename, spec in data.get("effectors", {}).items():
        mode = spec.get("mode", "position")
        if mode not in EFFECTOR_MODES:
            raise RigConfigError(f"{path}: effectors.{ename}.mode must be one of {EFFECTOR_MODES}")
        normal = np.asarray(spec.get("normal", (1.0, 0.0, 0.0)), dtype=float)
        effectors[ename] = EffectorSpec(ename, str(spec.get("frame", ename)), mode, normal / np.linalg.norm(normal))
    companions = {}
    for cname, spec in data.get("companions", {}).items():
        curdf = require((Path(robots_dir) / spec.get("robot", cname) / "robot.urdf").resolve())
        companions[cname] = Companion(cname, curdf, _pose(spec, f"companions.{cname}"))
    landmarks = {}
    for i, spec in enumerate(data.get("landmarks", [])):
        lname = str(spec["name"])
        effector = str(spec.get("effector", ""))
        if effector not in effectors:
            raise RigConfigError(f"{path}: landmark {lname!r} constrains unknown effector {effector!r}")
        companion = spec.get("companion")
        if companion is not None:
            if companion not in companions:
                raise RigConfigError(f"{path}: landmark {lname!r} sits on unknown companion {companion!r}")
            offset = _urdf_frame(companions[companion].urdf_path, str(spec.get("frame", lname)))
            landmarks[lname] = Landmark(lname, companions[companion].pose @ offset, effector, companion, offset)
        else:
            landmarks[lname] = Landmark(lname, _pose(spec, f"landmarks[{i}]"), effector)
    props = [_prop(p, i) for i, p in enumerate(data.get("props", []))]
    for prop in props:
        if prop.landmark is not None and prop.landmark not in landmarks:
            raise RigConfigError(f"{path}: prop {prop.name!r} follows unknown landmark {prop.landmark!r}")
    return RigConfig(name=str(data.get("name", name)), urdf_path=urdf_path, base_pose=_pose(data.get("base", {}), "base"),
                     joint_names=joint_names, joint_limits=joint_limits, ready_q=ready_q, effectors=effectors,
                     props=props, landmarks=landmarks, companions=companions, world=str(data.get("world", "")),
                     learning=_learning(data.get("learning", {}), str(path)))
