"""Demonstrations from/to CSV and NPZ, reproductions to a joint-trajectory CSV, safe names.

Demonstration CSV (one demonstration per file): a header row, then one row per sample, comma
separated, numbers written exactly (17 significant digits). Lines starting with ``#`` are
comments. Columns, in any order:

- ``t`` -- time in seconds, uniform step (required);
- ``effector/<name>/x|y|z|qw|qx|qy|qz`` -- world pose of an effector: metres + unit quaternion
  (at least one effector, all seven columns);
- ``joint/<name>`` -- joint angle in radians (names of the robot's actuated joints);
- ``landmark/<name>/x|y|z|qw|qx|qy|qz`` -- the landmark's pose, the same on every row.

Demonstration NPZ (``numpy.savez``, no pickles): per demonstration ``i`` the arrays
``demo<iiii>/t (T,)``, ``demo<iiii>/effector/<name> (T, 7)``, ``demo<iiii>/joint/<name> (T,)``,
``demo<iiii>/landmark/<name> (7,)`` and text ``demo<iiii>/name``; a file with the same keys
without the ``demo<iiii>/`` prefix holds one demonstration.

Reproduction joint CSV: header ``time,<joint>,<joint>,...``; seconds and radians.
"""

from __future__ import annotations

import io
import os
import re
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from teach_app.session.checks import SessionError
from teach_app.session.storage import MAX_UPLOAD_BYTES, journal_dir
from teach_app.session.h5_write import POSE_FIELDS
from teach_app.session.data import Demonstration, Reproduction, checked_demonstration, new_uid
from teach_app.session.regular import check_regular, read_regular_file

Source = str | os.PathLike | bytes


def _read_source(source: Source, max_bytes: int, what: str) -> tuple[bytes, str]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        data, label = bytes(source), what
    else:
        path = Path(source)
        label = path.name
        if check_regular(path, "import file").st_size > max_bytes:
            raise SessionError(f"{label} is larger than the {max_bytes / 2**20:.0f} MB import limit.")
        data = read_regular_file(path, max_bytes=max_bytes, what="import file")
    if len(data) > max_bytes:
        raise SessionError(f"{label} is larger than the {max_bytes / 2**20:.0f} MB import limit.")
    return data, label


def _fmt(x: np.ndarray) -> np.ndarray:
    return np.char.mod("%.17g", x)


def write_demonstration_csv(demo: Demonstration, path: str | os.PathLike) -> Path:
    """Write ``demo`` as a demonstration CSV (exact round trip through :func:`read_demonstration_csv`)."""
    cols, data = ["t"], [demo.t[:, None]]
    for e, pose in demo.poses.items():
        cols += [f"effector/{e}/{c}" for c in POSE_FIELDS]
        data.append(pose)
    for j, q in demo.joints.items():
        cols.append(f"joint/{j}")
        data.append(q[:, None])
    for name, pose in demo.landmarks.items():
        cols += [f"landmark/{name}/{c}" for c in POSE_FIELDS]
        data.append(np.broadcast_to(pose, (demo.t.shape[0], 7)))
    rows = _fmt(np.concatenate(data, axis=1))
    text = f"# teach_app demonstration {demo.name!r} ({demo.source})\n" + ",".join(cols) + "\n"
    text += "\n".join(",".join(r) for r in rows) + "\n"
    path = Path(path)
    path.write_text(text)
    return path


def _group_poses(columns: list[str], block: np.ndarray, prefix: str, label: str) -> dict[str, np.ndarray]:
    names = list(dict.fromkeys(c.split("/")[1] for c in columns if c.startswith(prefix + "/")))
    out = {}
    for name in names:
        want = [f"{prefix}/{name}/{c}" for c in POSE_FIELDS]
        missing = [w for w in want if w not in columns]
        if missing:
            raise SessionError(f"{label} lacks column(s) {', '.join(missing)}.")
        out[name] = block[:, [columns.index(w) for w in want]]
    return out


def read_demonstration_csv(source: Source, robot: str, *, name: str | None = None,
                           max_bytes: int = MAX_UPLOAD_BYTES) -> Demonstration:
    """A validated demonstration (``source="import"``) from a demonstration CSV (path or bytes).

    ``robot`` is the robot whose joint names the ``joint/...`` columns must use.
    """
    data, label = _read_source(source, max_bytes, "the CSV file")
    try:
        lines = [ln for ln in data.decode("utf-8").splitlines() if ln.strip() and not ln.startswith("#")]
    except UnicodeDecodeError:
        raise SessionError(f"{label} is not UTF-8 text.") from None
    if len(lines) < 3:
        raise SessionError(f"{label} needs a header row and at least two rows of samples.")
    columns = [c.strip() for c in lines[0].split(",")]
    if len(set(columns)) != len(columns):
        raise SessionError(f"{label} header repeats a column.")
    for c in columns:
        if c != "t" and not re.fullmatch(r"(effector|landmark)/[^/]+/(x|y|z|qw|qx|qy|qz)|joint/[^/]+", c):
            raise SessionError(f"{label} column {c!r} is not 't', 'effector/<name>/<x|y|z|qw|qx|qy|qz>', "
                               "'joint/<name>' or 'landmark/<name>/<...>'.")
    if "t" not in columns:
        raise SessionError(f"{label} has no 't' column (time in seconds).")
    try:
        block = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2, dtype=float)
    except ValueError as exc:
        raise SessionError(f"{label} has a row that is not {len(columns)} numbers ({exc}).") from None
    if block.shape[1] != len(columns):
        raise SessionError(f"{label} rows have {block.shape[1]} values for {len(columns)} columns.")
    landmarks = _group_poses(columns, block, "landmark", label)
    for lm, pose in landmarks.items():
        if not (pose == pose[0]).all():
            raise SessionError(f"{label} landmark {lm!r} moves during the demonstration; its columns "
                               "must hold the same pose on every row.")
    return checked_demonstration(
        block[:, columns.index("t")], _group_poses(columns, block, "effector", label),
        {c[len("joint/"):]: block[:, i] for i, c in enumerate(columns) if c.startswith("joint/")},
        {lm: pose[0] for lm, pose in landmarks.items()},
        name=name if name is not None else Path(label).stem, source="import", enabled=True,
        uid=new_uid(), robot=robot, where=label)


def write_demonstrations_npz(demos: Sequence[Demonstration], path: str | os.PathLike) -> Path:
    """Write demonstrations to one NPZ file (see the module docstring for the keys)."""
    arrays: dict[str, np.ndarray] = {}
    for i, demo in enumerate(demos):
        p = f"demo{i:04d}/"
        arrays[p + "t"] = demo.t
        arrays[p + "name"] = np.array(demo.name)
        arrays |= {p + f"effector/{e}": v for e, v in demo.poses.items()}
        arrays |= {p + f"joint/{j}": v for j, v in demo.joints.items()}
        arrays |= {p + f"landmark/{n}": v for n, v in demo.landmarks.items()}
    path = Path(path)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def read_demonstrations_npz(source: Source, robot: str, *,
                            max_bytes: int = MAX_UPLOAD_BYTES) -> list[Demonstration]:
    """Validated demonstrations (``source="import"``) from an NPZ file (path or bytes)."""
    data, label = _read_source(source, max_bytes, "the NPZ file")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            if sum(i.file_size for i in zf.infolist()) > max_bytes:
                raise SessionError(f"{label} unpacks to more than {max_bytes / 2**20:.0f} MB.")
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except SessionError:
        raise
    except Exception as exc:
        raise SessionError(f"{label} is not a readable NPZ file ({exc}).") from None
    groups: dict[str, dict[str, np.ndarray]] = {}
    for key, value in arrays.items():
        m = re.fullmatch(r"(demo\d{4}/)?(t|name|(?:effector|joint|landmark)/[^/]+)", key)
        if not m:
            raise SessionError(f"{label} key {key!r} is not t, name, effector/<e>, joint/<j> or "
                               "landmark/<l> (optionally after demo<iiii>/).")
        groups.setdefault(m.group(1) or "", {})[m.group(2)] = value
    demos = []
    for prefix in sorted(groups):
        g, where = groups[prefix], f"{label} {prefix.rstrip('/') or 'demonstration'}"
        if "t" not in g:
            raise SessionError(f"{where} has no 't' array.")
        name = g.get("name", np.array(prefix.rstrip("/") or Path(label).stem))
        if name.dtype.kind != "U" or name.shape != ():
            raise SessionError(f"{where} 'name' must be a text scalar.")

        def part(kind: str) -> dict[str, np.ndarray]:
            return {k.split("/", 1)[1]: v for k, v in g.items() if k.startswith(kind + "/")}

        demos.append(checked_demonstration(g["t"], part("effector"), part("joint"), part("landmark"),
                                           name=str(name), source="import", enabled=True,
                                           uid=new_uid(), robot=robot, where=where))
    if not demos:
        raise SessionError(f"{label} holds no demonstration.")
    return demos


def reproduction_csv_text(reproduction: Reproduction, joint_names: Sequence[str] | None = None) -> str:
    """A reproduction's joint trajectory as CSV text: ``time,<joint>...`` (s, rad), one row a
    step, the joints in ``joint_names`` order (default: the reproduction's)."""
    if not reproduction.joints:
        raise SessionError(f"reproduction {reproduction.name!r} has no joint trajectory; convert "
                           "it to joint angles with the robot's kinematics first.")
    names = list(joint_names) if joint_names is not None else list(reproduction.joints)
    missing = [n for n in names if n not in reproduction.joints]
    if missing:
        raise SessionError(f"reproduction {reproduction.name!r} has no joint(s) {', '.join(missing)}.")
    block = np.column_stack([reproduction.t] + [reproduction.joints[n] for n in names])
    return ",".join(["time"] + names) + "\n" + "\n".join(",".join(r) for r in _fmt(block)) + "\n"


def write_reproduction_csv(reproduction: Reproduction, path: str | os.PathLike,
                           joint_names: Sequence[str] | None = None) -> Path:
    """Write a reproduction's joint trajectory as CSV (:func:`reproduction_csv_text`) to ``path``."""
    text = reproduction_csv_text(reproduction, joint_names)  # checked before the file is touched
    path = Path(path)
    path.write_text(text)
    return path


_SESSION_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9 _.\-]{0,99}")


def resolve_session_path(sessions_dir: str | os.PathLike, name: str) -> Path:
    """The file for session ``name`` (from the UI) inside ``sessions_dir``; ``.h5`` is appended.

    Raises :class:`SessionError` (a ``ValueError``) for an empty name, absolute paths, ``..``,
    sub-folders, characters other than letters, digits, space, ``_ - .``, and for a file or
    journal that is a symlink pointing out of the folder.
    """
    if not isinstance(name, str):
        raise SessionError(f"session name must be text, not {type(name).__name__}.")
    name = name.strip()
    if not name:
        raise SessionError("session name is empty: type a name such as 'tennis'.")
    if name.startswith(("/", "\\", "~")) or re.match(r"[A-Za-z]:", name) or os.path.isabs(name):
        raise SessionError(f"session name {name!r} is an absolute path; give a plain name, it is "
                           "saved in the sessions folder.")
    if ".." in re.split(r"[/\\]", name):
        raise SessionError(f"session name {name!r} contains '..'; give a plain name.")
    if "/" in name or "\\" in name:
        raise SessionError(f"session name {name!r} names a sub-folder; give a plain name.")
    if not _SESSION_NAME.fullmatch(name):
        raise SessionError(f"session name {name!r} has characters that are not allowed; use "
                           "letters, digits, spaces, '_', '-' and '.' (at most 100, not starting "
                           "with '.').")
    if not name.endswith(".h5"):
        name += ".h5"
    base = Path(sessions_dir).resolve()
    path = base / name
    for p in (path, journal_dir(path)):
        if p.is_symlink() and not p.resolve().is_relative_to(base):
            raise SessionError(f"session {name!r} is a symlink pointing outside the sessions "
                               "folder; choose another name.")
    if path.exists() and not path.is_file():
        raise SessionError(f"session {name!r} exists but is not a file; choose another name.")
    return path
