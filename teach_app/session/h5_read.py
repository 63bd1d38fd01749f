"""Reading session files: validating schema 2 and migrating older schemas (see h5_write).

The file's structure is inspected first (:mod:`teach_app.session.h5_inspect`: no links,
virtual or external data, filters or unwritten data), then shapes, dtypes and declared sizes
are checked before any array is read, so a damaged or hostile file cannot make us allocate
without bound or read anything outside it; every problem is a :class:`SessionError` naming
the field.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from typing import Any

import h5py
import numpy as np

from teach_app.session.checks import MAX_CHANNELS, MAX_DEMONSTRATIONS, SessionError, check_key
from teach_app.session.h5_inspect import inspect_file
from teach_app.session.h5_write import FORMAT, POSE_FIELDS, SCHEMA_VERSION, check_seal
from teach_app.session.fusion import check_fusion
from teach_app.session.data import (
    Demonstration, ModelRecord, Reproduction, Session, checked_demonstration,
)


class Budget:
    """Caps the bytes a file may make us allocate (declared sizes vs. the real file size)."""

    def __init__(self, file_size: int):
        self.left = 8 * file_size + 2**20

    def take(self, ds: h5py.Dataset, where: str) -> None:
        nbytes = int(np.prod(ds.shape, dtype=np.float64)) * ds.dtype.itemsize
        if nbytes > self.left:
            raise SessionError(f"{where} declares {nbytes} bytes of data, more than the file "
                               "can hold: the file is damaged.")
        self.left -= nbytes


def get(group: h5py.Group, key: str, where: str, kind: type = h5py.Dataset) -> Any:
    obj = group.get(key)
    if obj is None:
        raise SessionError(f"{where} is missing.")
    if not isinstance(obj, kind):
        raise SessionError(f"{where} is a {type(obj).__name__}, expected a {kind.__name__}.")
    return obj


def attr(obj: Any, key: str, where: str, kind: type | tuple = str) -> Any:
    if key not in obj.attrs:
        raise SessionError(f"{where} attribute {key!r} is missing.")
    value = obj.attrs[key]
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, np.generic):
        value = value.item()
    if kind is int and isinstance(value, bool) or not isinstance(value, kind):
        raise SessionError(f"{where} attribute {key!r} is {type(value).__name__}, not "
                           f"{getattr(kind, '__name__', kind)}.")
    return value


def json_attr(obj: Any, key: str, where: str, kind: type) -> Any:
    return load_json(attr(obj, key, where), f"{where} attribute {key!r}", kind)


def load_json(text: str, where: str, kind: type) -> Any:
    try:
        value = json.loads(text)
    except ValueError:
        raise SessionError(f"{where} is not valid JSON.") from None
    if not isinstance(value, kind):
        raise SessionError(f"{where} holds {type(value).__name__}, expected {kind.__name__}.")
    return value


def text(group: h5py.Group, key: str, where: str, budget: Budget) -> str:
    ds = get(group, key, where)
    if ds.shape != () or ds.dtype.kind not in "OS":
        raise SessionError(f"{where} must be a scalar text dataset, not {ds.dtype}{ds.shape}.")
    value = ds[()]
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def array(group: h5py.Group, key: str, where: str, budget: Budget, ndim: int) -> np.ndarray:
    ds = get(group, key, where)
    if ds.dtype.kind != "f" or ds.dtype.itemsize != 8:
        raise SessionError(f"{where} has dtype {ds.dtype}; session arrays are float64.")
    if ds.ndim != ndim:
        raise SessionError(f"{where} has shape {ds.shape}; expected {ndim} dimensions.")
    budget.take(ds, where)
    return np.asarray(ds[()], dtype=np.float64)


def _split_columns(columns: list, width: int, where: str) -> tuple[list[str], list[str]]:
    if len(columns) != width or not all(isinstance(c, str) for c in columns) or columns[:1] != ["t"]:
        raise SessionError(f"{where} attribute 'columns' must list {width} names starting "
                           "with 't'.")
    effectors, joints, i = [], [], 1
    while i < width and columns[i].startswith("effector/"):
        name = columns[i][len("effector/"):].rsplit("/", 1)[0]
        if columns[i:i + 7] != [f"effector/{name}/{c}" for c in POSE_FIELDS]:
            raise SessionError(f"{where} columns for effector {name!r} must be "
                               f"{', '.join(POSE_FIELDS)} in that order.")
        effectors.append(name)
        i += 7
    for c in columns[i:]:
        if not c.startswith("joint/"):
            raise SessionError(f"{where} column {c!r} is neither 'effector/...' nor 'joint/...'.")
        joints.append(c[len("joint/"):])
    return effectors, joints


def read_demo(ds: Any, where: str, robot: str, budget: Budget) -> Demonstration:
    if not isinstance(ds, h5py.Dataset):
        raise SessionError(f"{where} is a {type(ds).__name__}, expected a dataset.")
    if ds.dtype.kind != "f" or ds.dtype.itemsize != 8 or ds.ndim != 2:
        raise SessionError(f"{where} is {ds.dtype}{ds.shape}; expected a float64 (T, columns) array.")
    if ds.shape[1] > 1 + 8 * MAX_CHANNELS:
        raise SessionError(f"{where} has {ds.shape[1]} columns; the limit is {1 + 8 * MAX_CHANNELS}.")
    effectors, joints = _split_columns(json_attr(ds, "columns", where, list), ds.shape[1], where)
    names = json_attr(ds, "landmark_names", where, list)
    if "landmark_poses" not in ds.attrs:
        raise SessionError(f"{where} attribute 'landmark_poses' is missing.")
    lm = np.asarray(ds.attrs["landmark_poses"])
    if lm.dtype.kind != "f" or lm.shape != (len(names), 7):
        raise SessionError(f"{where} attribute 'landmark_poses' is {lm.dtype}{lm.shape}; expected "
                           f"float64 ({len(names)}, 7) for landmark_names {names}.")
    if not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
        raise SessionError(f"{where} attribute 'landmark_names' must be distinct names.")
    if len(set(effectors)) != len(effectors) or len(set(joints)) != len(joints):
        raise SessionError(f"{where} attribute 'columns' repeats an effector or joint.")
    enabled = ds.attrs.get("enabled")
    if not isinstance(enabled, (np.integer, np.bool_, bool, int)) or int(enabled) not in (0, 1):
        raise SessionError(f"{where} attribute 'enabled' must be 0 or 1.")
    budget.take(ds, where)
    block = ds[()]
    return checked_demonstration(
        block[:, 0],
        {e: block[:, 1 + 7 * i:8 + 7 * i] for i, e in enumerate(effectors)},
        {j: block[:, 1 + 7 * len(effectors) + i] for i, j in enumerate(joints)},
        dict(zip(names, lm)),
        name=attr(ds, "name", where), source=attr(ds, "source", where), enabled=bool(enabled),
        uid=attr(ds, "uid", where), robot=robot, where=where)


def _keys(group: h5py.Group, where: str, limit: int) -> list[str]:
    if len(group) > limit:
        raise SessionError(f"{where} holds {len(group)} entries; the limit is {limit}.")
    return list(group.keys())


def _numbered(group: h5py.Group, where: str) -> list[str]:
    """Keys 0000, 0001, ... matching the group's 'count' attribute (so a deletion is noticed)."""
    keys = _keys(group, where, MAX_DEMONSTRATIONS)
    count = attr(group, "count", where, int)
    if len(keys) != count or keys != [f"{i:04d}" for i in range(count)]:
        raise SessionError(f"{where} must hold {count} entries named 0000, 0001, ... in order; it "
                           f"holds {len(keys)}.")
    return keys


def _named(group: h5py.Group, key: str, where: str) -> list[str]:
    """Keys in the order of the group's JSON list attribute ``key`` (so a deletion is noticed)."""
    names = json_attr(group, key, where, list)
    keys = _keys(group, where, MAX_CHANNELS)
    if sorted(keys) != sorted(names) or len(set(names)) != len(names):
        raise SessionError(f"{where} holds {sorted(keys)} but its attribute {key!r} lists {names}.")
    return names


def read_demos(f: h5py.File, robot: str, budget: Budget) -> list[Demonstration]:
    dg = get(f, "demos", "group 'demos'", h5py.Group)
    demos = [read_demo(dg[k], f"demonstration {int(k)}", robot, budget)
             for k in _numbered(dg, "group 'demos'")]
    uids = [d.uid for d in demos]
    if len(set(uids)) != len(uids):
        raise SessionError("group 'demos' holds two demonstrations with the same 'uid'.")
    return demos


def read_sections(f: h5py.File, session: Session, sections: set[str], budget: Budget) -> None:
    """Read the small sections into ``session`` (validated)."""
    if "meta" in sections:
        session.notes = text(f, "notes", "dataset 'notes'", budget)
        session.created = attr(f, "created", "file")
        lg = get(f, "landmarks", "group 'landmarks'", h5py.Group)
        session.landmarks = {}
        for name in _named(lg, "names", "group 'landmarks'"):
            pose = array(lg, name, f"landmark {name!r}", budget, 1)
            session.set_landmark(check_key(name, "landmark"), pose)
    if "models" in sections:
        mg = get(f, "models", "group 'models'", h5py.Group)
        session.models = {}
        for frame in _named(mg, "frames", "group 'models'"):
            where = f"model {frame!r}"
            g = get(mg, frame, where, h5py.Group)
            arrays = {key: array(g, key, f"{where} '{key}'", budget, nd)
                      for key, nd in (("priors", 1), ("trans", 2), ("means", 2), ("covs", 3))}
            settings = load_json(text(g, "settings", f"{where} 'settings'", budget), f"{where} 'settings'", dict)
            # Files before the finals dataset kept them in the settings (migrated here).
            finals = settings.pop("finals", None)
            if "finals" in g:
                finals = array(g, "finals", f"{where} 'finals'", budget, 1)
            ends = array(g, "ends", f"{where} 'ends'", budget, 2) if "ends" in g else None
            goal = {key: array(g, key, f"{where} '{key}'", budget, nd) if key in g else None
                    for key, nd in (("goal_mean", 1), ("goal_cov", 2))}  # a TP-HMM frame's
            session.set_model(check_key(frame, "model frame"),
                              ModelRecord(**arrays, settings=settings, finals=finals, ends=ends, **goal))
        check_fusion(session.models)  # the frames of one TP-HMM agree
    if "reproductions" in sections:
        rg = get(f, "reproductions", "group 'reproductions'", h5py.Group)
        keys = _numbered(rg, "group 'reproductions'")
        session.reproductions = []
        for k in keys:
            where = f"reproduction {int(k)}"
            g = get(rg, k, where, h5py.Group)
            jds = get(g, "joints", f"{where} 'joints'")
            names = json_attr(jds, "joint_names", f"{where} 'joints'", list)
            joints = array(g, "joints", f"{where} 'joints'", budget, 2)
            if joints.shape[1] != len(names) or not all(isinstance(n, str) for n in names):
                raise SessionError(f"{where} 'joints' has {joints.shape[1]} columns for "
                                   f"{len(names)} joint_names.")
            start = array(g, "start", f"{where} 'start'", budget, 1)
            settings = load_json(text(g, "settings", f"{where} 'settings'", budget), f"{where} 'settings'", dict)
            session.add_reproduction(Reproduction(
                attr(g, "name", where), array(g, "t", f"{where} 't'", budget, 1),
                array(g, "x", f"{where} 'x'", budget, 2),
                {n: joints[:, i] for i, n in enumerate(names)}, start if start.size else None, settings))


def _read_v2(f: h5py.File, budget: Budget) -> Session:
    session = Session.new(attr(f, "robot", "file"))
    session.modified = attr(f, "modified", "file")
    session.app_version = attr(f, "app_version", "file")
    read_sections(f, session, {"meta", "models", "reproductions"}, budget)
    session.demonstrations = read_demos(f, session.robot, budget)
    return session


def _read_v1(f: h5py.File, budget: Budget) -> Session:
    """Schema 1 (the prototype layout): a group per demonstration, quaternions (x, y, z, w).

    ``demos/<NNNN>/t (T,)``, ``demos/<NNNN>/poses/<effector> (T, 7)`` as x, y, z, qx, qy, qz, qw,
    ``demos/<NNNN>/joints/<name> (T,)``; group attributes name, source, enabled and
    ``landmarks`` (JSON name -> 7 numbers, same order); root attributes robot, created, notes,
    ``landmarks`` (JSON). No models or reproductions. Migrated: quaternions reordered to
    (w, x, y, z), fresh demonstration ids.
    """
    def wxyz(p: np.ndarray) -> np.ndarray:
        return np.concatenate([p[..., :3], p[..., 6:7], p[..., 3:6]], axis=-1)

    session = Session.new(attr(f, "robot", "file"))
    session.created = attr(f, "created", "file")
    session.modified = session.created
    session.notes = attr(f, "notes", "file")
    for name, pose in json_attr(f, "landmarks", "file", dict).items():
        session.set_landmark(check_key(name, "landmark"), wxyz(np.asarray(pose, dtype=float)))
    dg = get(f, "demos", "group 'demos'", h5py.Group)
    for i, k in enumerate(sorted(_keys(dg, "group 'demos'", MAX_DEMONSTRATIONS))):
        where = f"demonstration {i}"
        g = get(dg, k, where, h5py.Group)
        pg = get(g, "poses", f"{where} 'poses'", h5py.Group)
        jg = get(g, "joints", f"{where} 'joints'", h5py.Group)
        poses = {e: wxyz(array(pg, e, f"{where} 'poses' {e!r}", budget, 2)) for e in _keys(pg, where, MAX_CHANNELS)}
        joints = {j: array(jg, j, f"{where} 'joints' {j!r}", budget, 1) for j in _keys(jg, where, MAX_CHANNELS)}
        landmarks = {n: wxyz(np.asarray(p, dtype=float))
                     for n, p in json_attr(g, "landmarks", where, dict).items()}
        session.add_demonstration(array(g, "t", f"{where} 't'", budget, 1), poses, joints, landmarks,
                                  name=attr(g, "name", where), source=attr(g, "source", where),
                                  enabled=bool(attr(g, "enabled", where, (int, np.bool_, bool))))
    return session


#: Readers per schema version; older versions are migrated to the current data model.
READERS: dict[int, Callable[[h5py.File, Budget], Session]] = {1: _read_v1, 2: _read_v2}


def open_image(data: bytes | memoryview) -> h5py.File:
    """The file in the image ``data``, once its structure has passed
    :func:`~teach_app.session.h5_inspect.inspect_file` (nothing of its data read before)."""
    f = h5py.File(io.BytesIO(data), "r")
    try:
        inspect_file(f, data)
    except BaseException:
        f.close()
        raise
    return f


def schema_of(f: h5py.File) -> int:
    if attr(f, "format", "file") != FORMAT:
        raise SessionError(f"file attribute 'format' is not {FORMAT!r}: not a teach_app session.")
    version = attr(f, "schema_version", "file", int)
    if version > SCHEMA_VERSION:
        raise SessionError(f"file has schema_version {version}, written by a newer teach_app; this "
                           f"version reads up to {SCHEMA_VERSION}: upgrade teach_app.")
    if version not in READERS:
        raise SessionError(f"file attribute 'schema_version' is {version}; known versions are "
                           f"{', '.join(map(str, READERS))}.")
    return version


def parse_session(data: bytes | memoryview, where: str) -> tuple[Session, str | None]:
    """A validated session from a whole file image, and its save id. Only SessionError escapes."""
    save_id = check_seal(data, where)
    try:
        with open_image(data) as f:
            version = schema_of(f)
            kind = attr(f, "kind", "file") if version >= 2 else "session"
            if kind != "session":
                raise SessionError(f"file attribute 'kind' is {kind!r}: this is an autosave entry, "
                                   "not a session; open the session file beside its journal.")
            session = READERS[version](f, Budget(len(data)))
        return session, save_id
    except SessionError as exc:
        raise SessionError(f"{where}: {exc}") from None
    except Exception as exc:  # libhdf5 reports damage as OSError/KeyError/ValueError/...
        raise SessionError(f"{where}: could not be read as a session file ({type(exc).__name__}: "
                           f"{exc}); it is damaged or not a session.") from None
