"""The teaching session's data model: demonstrations, landmarks, learned models, reproductions.

Pure data plus validation (:mod:`teach_app.session.checks`); files live in
:mod:`teach_app.session.h5_write`, :mod:`teach_app.session.storage` (HDF5) and
:mod:`teach_app.session.exchange` (CSV/NPZ, paths). Import the public names from
:mod:`teach_app.session`.

Units: seconds, metres, radians; poses are ``(7,)`` ``(x, y, z, qw, qx, qy, qz)`` in the world
frame (see :mod:`teach_app.poses`). Arrays are float64 and copied on the way in, so a
demonstration never changes behind the session's back.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import teach_app
from teach_app.poses import pose_relative, quat_continuous
from teach_app.session.checks import (
    MAX_CHANNELS, MAX_DEMONSTRATIONS, MAX_STATES, MAX_TEXT, SOURCES, SessionError,
    as_float_array, check_key, check_pose_map, check_robot_known, check_series_map,
    check_settings, check_text, check_time, digest, new_uid, now_iso,
    robot_joint_names,
)
from teach_app.session.fusion import checked_goal
from teach_app.session.model_settings import check_model_settings, check_reproduction_settings


@dataclass(eq=False)
class Demonstration:
    """One demonstration: uniform time stamps, effector poses, joint angles, landmark poses.

    Attributes:
        t: ``(T,)`` time stamps in seconds at a uniform step.
        poses: effector -> ``(T, 7)`` world position (m) + unit quaternion (w, x, y, z).
        joints: joint name -> ``(T,)`` angle in radians.
        landmarks: landmark name -> ``(7,)`` world pose of the landmark during the demonstration.
        name: shown in the UI.
        source: "drag", "script" or "import".
        enabled: whether learning uses it.
        uid: stable identifier (the autosave journal refers to demonstrations by it).
    """

    t: np.ndarray
    poses: dict[str, np.ndarray]
    joints: dict[str, np.ndarray]
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""
    source: str = "script"
    enabled: bool = True
    uid: str = field(default_factory=new_uid)

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        """The time step in seconds."""
        return float((self.t[-1] - self.t[0]) / (self.t.shape[0] - 1))


def checked_demonstration(t: Any, poses: Any, joints: Any, landmarks: Any, *, name: Any,
                          source: Any, enabled: Any, uid: Any, robot: str,
                          where: str = "demonstration") -> Demonstration:
    """Validate and copy every part of a demonstration (raises SessionError)."""
    t = as_float_array(t, f"{where} 't'", (None,))
    check_time(t, f"{where} 't'")
    n = t.shape[0]
    if not isinstance(poses, Mapping) or not poses:
        raise SessionError(f"{where} 'poses' must map at least one effector to a (T, 7) array.")
    if len(poses) > MAX_CHANNELS:
        raise SessionError(f"{where} 'poses' has {len(poses)} effectors; the limit is {MAX_CHANNELS}.")
    poses = check_pose_map(poses, f"{where} 'poses'", n)
    joints = check_series_map(joints or {}, f"{where} 'joints'", n, robot_joint_names(robot), robot)
    landmarks = check_pose_map(landmarks or {}, f"{where} 'landmarks'", None)
    check_text(name, f"{where} 'name'")
    if source not in SOURCES:
        raise SessionError(f"{where} 'source' is {source!r}; use one of {', '.join(SOURCES)}.")
    if not isinstance(enabled, (bool, np.bool_)):
        raise SessionError(f"{where} 'enabled' must be true or false, not {enabled!r}.")
    if not isinstance(uid, str) or not re.fullmatch(r"[0-9a-f]{32}", uid):
        raise SessionError(f"{where} 'uid' {uid!r} is not 32 hex digits.")
    return Demonstration(t, poses, joints, landmarks, name, source, bool(enabled), uid)


@dataclass(eq=False)
class ModelRecord:
    """A learned HMM for one landmark frame, as plain arrays, with the settings that made it.

    Attributes:
        priors: ``(K,)`` initial state probabilities.
        trans: ``(K, K)`` transition probabilities (rows sum to 1).
        means: ``(K, D)`` state means.
        covs: ``(K, D, D)`` state covariances (symmetric positive definite).
        settings: JSON-serialisable dict (n_states, dims, regularisation, BIC values, ...);
            the keys a fit writes are checked (:mod:`teach_app.session.model_settings`).
        finals: ``(K,)`` where the demonstrations end (``HMM.finals``), or None if unknown.
        ends: ``(K, D)`` where the demonstrations ended per state (``HMM.ends``, the
            reproduction's goal), or None if unknown (files before it).
        goal_mean, goal_cov: ``(D,)``, ``(D, D)`` where the demonstrations end seen from this
            frame (a frame of a task-parameterized HMM, ``settings["fusion"] == "tp-hmm"``:
            :mod:`teach_app.session.fusion`), or None.
    """

    priors: np.ndarray
    trans: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    settings: dict = field(default_factory=dict)
    finals: np.ndarray | None = None
    ends: np.ndarray | None = None
    goal_mean: np.ndarray | None = None
    goal_cov: np.ndarray | None = None

    @classmethod
    def from_model(cls, model: Any, **settings: Any) -> "ModelRecord":
        """The record (float64 copies) of a fitted model with ``priors``/``trans``/``means``/``covs``
        and maybe ``finals`` (e.g. an HMM)."""
        finals, ends = getattr(model, "finals", None), getattr(model, "ends", None)
        return cls(*(np.array(a, dtype=float) for a in (model.priors, model.trans, model.means, model.covs)),
                   settings, *(None if a is None else np.array(a, dtype=float) for a in (finals, ends)))

    def hmm(self) -> Any:
        """The :class:`teach_app.model.HMM` of these parameters (``ValueError`` if they are invalid)."""
        from teach_app.model import HMM  # the session package opens without the model's scipy

        return HMM.from_params(self.priors, self.trans, self.means, self.covs, finals=self.finals, ends=self.ends)

    def checked(self, where: str = "model") -> "ModelRecord":
        """A validated float64 copy (raises SessionError): the session's limits on K and D,
        the model's own check of given parameters (:func:`teach_app.model.hmm.check_params`),
        settings that JSON can store."""
        from teach_app.model.hmm import check_params, checked_ends

        shape = np.shape(self.means)
        if len(shape) == 2 and not (1 <= shape[0] <= MAX_STATES and 1 <= shape[1] <= MAX_CHANNELS):
            raise SessionError(f"{where} 'means' has shape {shape}; use 1 to {MAX_STATES} states of 1 to "
                               f"{MAX_CHANNELS} dimensions.")
        try:
            arrays = check_params(self.priors, self.trans, self.means, self.covs, self.finals,
                                  label=lambda name: f"{where} {name!r}")
        except ValueError as exc:
            raise SessionError(f"{exc}.") from None
        try:
            ends = None if self.ends is None else checked_ends(self.ends, arrays[2].shape)
        except ValueError as exc:
            raise SessionError(f"{where} {exc}.") from None
        *arrays, finals = arrays
        k, d = arrays[2].shape
        settings = check_model_settings(check_settings(self.settings, f"{where} 'settings'"), k, d,
                                        f"{where} 'settings'")
        goal = None if self.goal_mean is None and self.goal_cov is None else checked_goal(
            self.goal_mean, self.goal_cov, d, where)
        return ModelRecord(*arrays, settings, finals, ends, *(goal or (None, None)))


@dataclass(eq=False)
class Reproduction:
    """A reproduced motion.

    Attributes:
        name: shown in the UI.
        t: ``(T,)`` time stamps in seconds (strictly increasing).
        x: ``(T, P)`` task-space positions (m).
        joints: joint name -> ``(T,)`` radians (empty if not converted to joint space).
        start: ``(P,)`` start point of the rollout, or None.
        settings: JSON-serialisable dict (controller, model frame, ...).
    """

    name: str
    t: np.ndarray
    x: np.ndarray
    joints: dict[str, np.ndarray] = field(default_factory=dict)
    start: np.ndarray | None = None
    settings: dict = field(default_factory=dict)

    def checked(self, robot: str, where: str = "reproduction") -> "Reproduction":
        """A validated float64 copy (raises SessionError)."""
        check_text(self.name, f"{where} 'name'")
        t = as_float_array(self.t, f"{where} 't'", (None,))
        check_time(t, f"{where} 't'", uniform=False)
        x = as_float_array(self.x, f"{where} 'x'", (t.shape[0], None))
        if not 1 <= x.shape[1] <= MAX_CHANNELS:
            raise SessionError(f"{where} 'x' has {x.shape[1]} columns; use 1 to {MAX_CHANNELS}.")
        joints = check_series_map(self.joints or {}, f"{where} 'joints'", t.shape[0],
                                  robot_joint_names(robot), robot)
        start = None if self.start is None else as_float_array(self.start, f"{where} 'start'", (None,))
        if start is not None and start.shape != (x.shape[1],):
            raise SessionError(f"{where} 'start' has {start.shape[0]} values; 'x' has {x.shape[1]} columns.")
        settings = check_reproduction_settings(check_settings(self.settings, f"{where} 'settings'"),
                                               x.shape[1], f"{where} 'settings'")
        return Reproduction(self.name, t, x, joints, start, settings)


def demonstration_in_frame(demo: Demonstration, effector: str, landmark: str | None = None) -> np.ndarray:
    """``(T, 7)`` pose of ``effector`` relative to ``landmark`` (as recorded with ``demo``).

    With ``landmark=None`` the world poses are returned. Quaternions are made continuous
    (first sample ``w >= 0``, no sign flips between samples), ready for learning.
    """
    if effector not in demo.poses:
        raise SessionError(f"demonstration {demo.name!r} has no effector {effector!r}; it has "
                           f"{', '.join(demo.poses)}.")
    pose = demo.poses[effector]
    if landmark is not None:
        if landmark not in demo.landmarks:
            raise SessionError(f"demonstration {demo.name!r} has no pose for landmark {landmark!r}"
                               f"; it has {', '.join(demo.landmarks) or 'none'}.")
        pose = pose_relative(demo.landmarks[landmark], pose)
    out = np.array(pose, dtype=float)
    out[:, 3:] = quat_continuous(out[:, 3:])
    return out




@dataclass(eq=False)
class StoreState:
    """Bookkeeping of what is already on disk for one session file (used by autosave).

    ``path`` is the resolved session file, ``save_id`` the id of its last full save, ``robot``
    the robot it was stored for, ``seq`` the
    number of the last journal entry, ``uids`` the demonstrations already stored (file or
    journal), ``sections`` the digests of the small sections as stored, ``token`` the
    session's :meth:`Session.state_token` when it was last stored.
    """

    path: Path
    save_id: str
    robot: str = ""
    seq: int = 0
    uids: set[str] = field(default_factory=set)
    sections: dict[str, str] = field(default_factory=dict)
    token: str = ""


@dataclass(eq=False)
class Session:
    """A teaching session: one robot, its landmarks, demonstrations, models, reproductions.

    Attributes:
        robot: robot name (a folder of robots/, e.g. "wam").
        landmarks: landmark name -> ``(7,)`` current world pose.
        demonstrations: the demonstrations, in the order shown.
        models: model frame (landmark name or "world") -> learned :class:`ModelRecord`.
        reproductions: reproduced motions.
        notes: free-form text.
        created, modified: ISO 8601 UTC times.
        app_version: teach_app version that last wrote the session.
        recovered: messages about what loading had to recover (autosave journal, temporary
            files of an interrupted save); empty for a clean load.
        recovered_from_autosave: True when the autosave journal held newer work than the file.
        path: the file this session was loaded from or last saved to, if any.
    """

    robot: str
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    demonstrations: list[Demonstration] = field(default_factory=list)
    models: dict[str, ModelRecord] = field(default_factory=dict)
    reproductions: list[Reproduction] = field(default_factory=list)
    notes: str = ""
    created: str = field(default_factory=now_iso)
    modified: str = ""
    app_version: str = teach_app.__version__
    recovered: list[str] = field(default_factory=list, repr=False)
    recovered_from_autosave: bool = field(default=False, repr=False)
    path: Path | None = field(default=None, repr=False)
    store: StoreState | None = field(default=None, repr=False)

    @classmethod
    def new(cls, robot: str) -> "Session":
        """An empty session for ``robot`` (checked against robots/)."""
        check_robot_known(robot)
        session = cls(robot=robot)
        session.modified = session.created
        session._clean_token = session.state_token()
        return session

    # -- demonstrations ----------------------------------------------------------------------

    def add_demonstration(self, t: Any, poses: Mapping[str, Any], joints: Mapping[str, Any],
                          landmarks: Mapping[str, Any] | None = None, *, name: str | None = None,
                          source: str = "script", enabled: bool = True) -> Demonstration:
        """Validate, copy and append a demonstration; returns it.

        ``t (T,)`` seconds at a uniform step; ``poses`` effector -> ``(T, 7)``; ``joints``
        joint name -> ``(T,)`` radians (names of the robot's actuated joints); ``landmarks``
        name -> ``(7,)`` landmark poses during the demonstration. Raises SessionError.
        """
        if len(self.demonstrations) >= MAX_DEMONSTRATIONS:
            raise SessionError(f"the session already holds {MAX_DEMONSTRATIONS} demonstrations.")
        demo = checked_demonstration(t, poses, joints, landmarks, name=self._free_name(name),
                                     source=source, enabled=enabled, uid=new_uid(), robot=self.robot,
                                     where=f"demonstration {len(self.demonstrations)}")
        self.demonstrations.append(demo)
        return demo

    def add(self, demo: Demonstration) -> Demonstration:
        """Validate, copy and append an existing :class:`Demonstration` (e.g. an imported one)."""
        return self.add_demonstration(demo.t, demo.poses, demo.joints, demo.landmarks,
                                      name=demo.name or None, source=demo.source, enabled=demo.enabled)

    def _free_name(self, name: str | None) -> str:
        if name is not None:
            return check_text(name, "demonstration 'name'")
        taken = {d.name for d in self.demonstrations}
        n = len(self.demonstrations) + 1
        while f"demo {n}" in taken:
            n += 1
        return f"demo {n}"

    def _index(self, i: int) -> int:
        if not isinstance(i, (int, np.integer)) or not -len(self.demonstrations) <= i < len(self.demonstrations):
            raise SessionError(f"there is no demonstration {i!r}; the session has "
                               f"{len(self.demonstrations)}.")
        return int(i) % len(self.demonstrations)

    def remove_demonstration(self, i: int) -> Demonstration:
        """Remove and return demonstration ``i``."""
        return self.demonstrations.pop(self._index(i))

    def rename_demonstration(self, i: int, name: str) -> None:
        self.demonstrations[self._index(i)].name = check_text(name, "demonstration 'name'")

    def set_enabled(self, i: int, flag: bool) -> None:
        """Include (True) or exclude (False) demonstration ``i`` from learning."""
        self.demonstrations[self._index(i)].enabled = bool(flag)

    def enabled_demonstrations(self) -> list[Demonstration]:
        return [d for d in self.demonstrations if d.enabled]

    # -- landmarks, models, reproductions ----------------------------------------------------

    def set_landmark(self, name: str, pose: Any) -> None:
        """Set the current world pose ``(7,)`` of landmark ``name``."""
        self.landmarks.update(check_pose_map({name: pose}, "landmark", None))

    def set_model(self, frame: str, model: ModelRecord) -> ModelRecord:
        """Store the learned model of ``frame`` (validated copy); returns it."""
        check_key(frame, "model frame")
        self.models[frame] = model.checked(f"model {frame!r}")
        return self.models[frame]

    def add_reproduction(self, reproduction: Reproduction) -> Reproduction:
        """Append a validated copy of ``reproduction``; returns it."""
        rep = reproduction.checked(self.robot, f"reproduction {len(self.reproductions)}")
        self.reproductions.append(rep)
        return rep

    # -- consistency -------------------------------------------------------------------------

    def validated(self) -> "Session":
        """A fully validated deep copy (raises SessionError naming the first bad field).

        Demonstration uids and the store bookkeeping are kept, so a validated copy can be
        stored in place of the original.
        """
        check_robot_known(self.robot)
        out = Session(robot=self.robot, notes=check_text(self.notes, "'notes'", MAX_TEXT),
                      created=check_text(self.created, "'created'", 64),
                      modified=check_text(self.modified, "'modified'", 64),
                      app_version=check_text(self.app_version, "'app_version'", 64))
        out.landmarks = check_pose_map(self.landmarks, "landmark", None)
        if len(self.demonstrations) > MAX_DEMONSTRATIONS:
            raise SessionError(f"the session holds {len(self.demonstrations)} demonstrations; "
                               f"the limit is {MAX_DEMONSTRATIONS}.")
        seen: set[str] = set()
        for i, d in enumerate(self.demonstrations):
            if not isinstance(d, Demonstration):
                raise SessionError(f"demonstration {i} is a {type(d).__name__}, not a Demonstration.")
            demo = checked_demonstration(d.t, d.poses, d.joints, d.landmarks, name=d.name,
                                         source=d.source, enabled=d.enabled, uid=d.uid,
                                         robot=self.robot, where=f"demonstration {i}")
            if demo.uid in seen:
                raise SessionError(f"demonstration {i} 'uid' repeats an earlier demonstration's.")
            seen.add(demo.uid)
            out.demonstrations.append(demo)
        if not isinstance(self.models, Mapping):
            raise SessionError("'models' must map frame names to ModelRecord.")
        for frame, model in self.models.items():
            check_key(frame, "model frame")
            if not isinstance(model, ModelRecord):
                raise SessionError(f"model {frame!r} is a {type(model).__name__}, not a ModelRecord.")
            out.models[frame] = model.checked(f"model {frame!r}")
        for i, rep in enumerate(self.reproductions):
            if not isinstance(rep, Reproduction):
                raise SessionError(f"reproduction {i} is a {type(rep).__name__}, not a Reproduction.")
            out.reproductions.append(rep.checked(self.robot, f"reproduction {i}"))
        return out

    def section_digests(self) -> dict[str, str]:
        """Content digests of the small sections the autosave journal rewrites when changed."""
        return {"meta": digest(self.robot, self.notes, self.created, self.landmarks),
                "models": digest(self.models),
                "reproductions": digest(self.reproductions)}

    def state_token(self) -> str:
        """Changes whenever anything a save would write changes (demo arrays are immutable)."""
        order = [(d.uid, d.name, bool(d.enabled), d.source) for d in self.demonstrations]
        return digest(order, self.section_digests())

    @property
    def dirty(self) -> bool:
        """True when the session holds changes that no save or autosave has stored yet."""
        stored = self.store.token if self.store is not None else getattr(self, "_clean_token", None)
        return self.state_token() != stored
