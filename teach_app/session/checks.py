"""Validation of session contents: `SessionError`, limits, names, arrays, robot joint names.

Every check raises :class:`SessionError` with one sentence naming the field (``where``) and the
problem. Used both when the program adds data and when a file is loaded.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import re
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from teach_app import resources

#: Where a demonstration came from.
SOURCES = ("drag", "script", "import")
#: Limits that keep a hostile or damaged file from allocating without bound.
MAX_SAMPLES = 1_000_000
MAX_DEMONSTRATIONS = 10_000
MAX_CHANNELS = 512
MAX_STATES = 1_000
MAX_TEXT = 1_000_000
#: Control steps of one reproduction (1000 s at 10 ms); its samples must fit MAX_SAMPLES.
MAX_REPRODUCTION_STEPS = 100_000
#: Tolerances: unit quaternions, uniform time step (relative to the step).
UNIT_TOL = 1e-6
STEP_TOL = 1e-6

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.:@\-]{0,63}$")
_ROBOT_RE = re.compile(r"^[a-z0-9_]{1,32}$")


class SessionError(ValueError):
    """A session, a session file or a value for it is invalid.

    The message is one sentence naming the field and the problem (and what to do). It is the
    only exception :func:`load_session` raises for a bad file. Being a ``ValueError``, it is also
    what the add/set methods raise for bad arguments and what path checks raise.
    """


def now_iso() -> str:
    """The current UTC time as ISO 8601 text (the format of ``created``/``modified``)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


def new_uid() -> str:
    """A fresh random identifier (32 hex digits) for a demonstration."""
    return uuid.uuid4().hex


# ---------------------------------------------------------------------------------------------
# Robot joint names, read from robots/<robot>/robot.urdf (no placo: a session opens fast).

_URDF_CACHE: dict[Path, tuple[int, tuple[str, ...]]] = {}


def known_robots(robots_dir: Path | None = None) -> list[str]:
    """Names of the robots that have ``robots/<name>/robot.urdf``."""
    base = Path(robots_dir or resources.ROBOTS_DIR)
    return sorted(p.parent.name for p in base.glob("*/robot.urdf"))


def robot_joint_names(robot: str, robots_dir: Path | None = None) -> tuple[str, ...] | None:
    """Actuated (non-fixed) joint names of ``robot``'s URDF in file order, or ``None`` if it has
    no URDF (then joint names are not checked)."""
    check_robot_name(robot)
    path = Path(robots_dir or resources.ROBOTS_DIR) / robot / "robot.urdf"
    try:
        mtime = path.stat().st_mtime_ns
    except OSError:
        return None
    cached = _URDF_CACHE.get(path)
    if cached and cached[0] == mtime:
        return cached[1]
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise SessionError(f"{path} cannot be read to check joint names ({exc}).") from None
    names = tuple(j.get("name") for j in root.iter("joint")
                  if j.get("type", "fixed") != "fixed" and j.get("name"))
    _URDF_CACHE[path] = (mtime, names)
    return names


def check_robot_name(robot: Any, where: str = "robot") -> str:
    """``robot`` if it is a plausible robot name (it becomes a folder name), else SessionError."""
    if not isinstance(robot, str) or not _ROBOT_RE.match(robot):
        raise SessionError(f"{where} {robot!r} is not a robot name: use lower-case letters, "
                           "digits and '_' (for example 'wam' or 'hoap3').")
    return robot


def check_robot_known(robot: str, where: str = "robot") -> None:
    """Reject a robot that is not in robots/ (skipped while robots/ holds no URDF at all)."""
    check_robot_name(robot, where)
    robots = known_robots()
    if robots and robot not in robots:
        raise SessionError(f"{where} {robot!r} is unknown; choose one of {', '.join(robots)}.")


# ---------------------------------------------------------------------------------------------
# Small validators. `where` names the field in the message, e.g. "demonstration 3 't'".

def check_key(name: Any, where: str) -> str:
    """A name used as a key (effector, joint, landmark, model frame)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise SessionError(f"{where} {name!r} is not a valid name: use 1-64 letters, digits or "
                           "'_.:@-', starting with a letter, digit or '_'.")
    return name


def check_text(value: Any, where: str, limit: int = 200) -> str:
    if not isinstance(value, str):
        raise SessionError(f"{where} must be text, not {type(value).__name__}.")
    if len(value) > limit:
        raise SessionError(f"{where} is {len(value)} characters long; the limit is {limit}.")
    return value


def as_float_array(value: Any, where: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """A float64 copy of ``value`` with the given shape (None = any length), all finite."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu" or arr.dtype.kind == "f" and arr.dtype.itemsize > 8:
        raise SessionError(f"{where} must hold real numbers, not dtype {arr.dtype}.")
    if arr.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if n is None else str(n) for n in shape) + (",)" if len(shape) == 1 else ")")
        raise SessionError(f"{where} has shape {arr.shape}; expected {want}.")
    arr = np.array(arr, dtype=np.float64, order="C")
    if not np.isfinite(arr).all():
        raise SessionError(f"{where} contains NaN or infinite values.")
    return arr


def check_unit_quaternions(q: np.ndarray, where: str) -> None:
    """``q (..., 4)`` must have unit norm (within UNIT_TOL)."""
    err = np.abs(np.einsum("...i,...i->...", q, q) - 1.0)
    if err.size and err.max() > 2 * UNIT_TOL:
        raise SessionError(f"{where} holds quaternions that are not unit length (norm off by "
                           f"up to {np.sqrt(err.max() + 1) - 1:.3g}); normalise them.")


def check_time(t: np.ndarray, where: str, uniform: bool = True) -> None:
    """Time stamps must increase strictly, and (if ``uniform``) at one step."""
    if t.shape[0] < 2:
        raise SessionError(f"{where} has {t.shape[0]} samples; a trajectory needs at least 2.")
    if t.shape[0] > MAX_SAMPLES:
        raise SessionError(f"{where} has {t.shape[0]} samples; the limit is {MAX_SAMPLES}.")
    dt = np.diff(t)
    if not (dt > 0).all():
        raise SessionError(f"{where} does not increase strictly (sample {int(np.argmin(dt > 0)) + 1}).")
    step = (t[-1] - t[0]) / (t.shape[0] - 1)
    if uniform and np.abs(dt - step).max() > STEP_TOL * step + 1e-12:
        raise SessionError(f"{where} is not uniformly sampled (steps from {dt.min():.6g} to "
                           f"{dt.max():.6g} s); resample the demonstration to one time step.")


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as plain Python (JSON) values."""
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def check_settings(settings: Any, where: str) -> dict:
    """A JSON-serialisable dict (stored as JSON text)."""
    if not isinstance(settings, dict):
        raise SessionError(f"{where} must be a dict, not {type(settings).__name__}.")
    try:
        text = json.dumps(settings, allow_nan=False, sort_keys=True, default=_plain)
    except (TypeError, ValueError) as exc:
        raise SessionError(f"{where} cannot be stored as JSON: {exc}.") from None
    if len(text) > MAX_TEXT:
        raise SessionError(f"{where} is {len(text)} bytes of JSON; the limit is {MAX_TEXT}.")
    return json.loads(text)


def check_pose_map(value: Any, where: str, n: int | None) -> dict[str, np.ndarray]:
    """name -> ``(n, 7)`` (or ``(7,)`` when ``n`` is None) unit-quaternion poses."""
    if not isinstance(value, Mapping):
        raise SessionError(f"{where} must map names to poses, not {type(value).__name__}.")
    out = {}
    for name, pose in value.items():
        check_key(name, f"{where} name")
        arr = as_float_array(pose, f"{where} {name!r}", (7,) if n is None else (n, 7))
        check_unit_quaternions(arr[..., 3:], f"{where} {name!r}")
        out[name] = arr
    return out


def check_series_map(value: Any, where: str, n: int, allowed: tuple[str, ...] | None,
                     robot: str) -> dict[str, np.ndarray]:
    """name -> ``(n,)`` series, names restricted to ``allowed`` joints when known."""
    if not isinstance(value, Mapping):
        raise SessionError(f"{where} must map joint names to arrays, not {type(value).__name__}.")
    if len(value) > MAX_CHANNELS:
        raise SessionError(f"{where} has {len(value)} joints; the limit is {MAX_CHANNELS}.")
    out = {}
    for name, series in value.items():
        check_key(name, f"{where} name")
        if allowed is not None and name not in allowed:
            raise SessionError(f"{where} names joint {name!r}, which robot {robot!r} does not "
                               f"have; its joints are {', '.join(allowed)}.")
        out[name] = as_float_array(series, f"{where} {name!r}", (n,))
    return out


# ---------------------------------------------------------------------------------------------

def digest(*parts: Any) -> str:
    """A content hash of nested dicts/lists/arrays/scalars (detects unsaved changes)."""
    h = hashlib.blake2b(digest_size=16)

    def feed(x: Any) -> None:
        if isinstance(x, np.ndarray):
            h.update(f"a{x.dtype.str}{x.shape}".encode())
            h.update(np.ascontiguousarray(x).tobytes())
        elif isinstance(x, dict):
            h.update(b"{")
            for k in sorted(x):
                feed(k)
                feed(x[k])
            h.update(b"}")
        elif isinstance(x, (list, tuple)):
            h.update(b"[")
            for v in x:
                feed(v)
            h.update(b"]")
        elif hasattr(x, "__dataclass_fields__"):
            feed(vars(x))
        else:
            h.update(repr(x).encode())
            h.update(b"|")

    feed(parts)
    return h.hexdigest()
