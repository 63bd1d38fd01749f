"""The HDF5 layout of session files (schema 2): writing it, and its integrity seal.

Only :class:`Session` -> bytes; reading (and migrating older schemas) is
:mod:`teach_app.session.h5_read`, where files go (atomic save, journal) is
:mod:`teach_app.session.storage`. The layout is documented in docs/session-format.md.

Integrity: every file written here starts with a 512-byte HDF5 *user block* (ignored by
h5py) holding a magic line and ``crc32=<hex> size=<bytes> save=<id>``; the CRC covers
everything after the block. A file that fails the seal is rejected before libhdf5 parses it,
so truncation and flipped bytes always give a clear :class:`SessionError`. Files without the
magic but with the HDF5 signature at offset 0 (written by other tools) are accepted unsealed.
"""

from __future__ import annotations

import io
import json
import os
import re
import stat
import zlib
from typing import Any

import h5py
import numpy as np

import teach_app
from teach_app.session.checks import SessionError
from teach_app.session.data import Demonstration, Session

SCHEMA_VERSION = 2
FORMAT = "teach_app session"
USERBLOCK = 512
MAGIC = b"\x89teach_app session\r\n\x1a\n"
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_SEAL_RE = re.compile(rb"crc32=([0-9a-f]{8}) size=([0-9]{1,15}) save=([0-9a-f]{32})\n")
POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
STR = h5py.string_dtype()


# --------------------------------------------------------------------------------------------
# Seal

def seal(buf: bytearray | memoryview, save_id: str) -> None:
    """Write the integrity header into the user block of an HDF5 image ``buf`` (in place)."""
    head = MAGIC + b"crc32=%08x size=%d save=%s\n" % (zlib.crc32(buf[USERBLOCK:]), len(buf),
                                                     save_id.encode())
    buf[:USERBLOCK] = head.ljust(USERBLOCK, b"\0")


def seal_file(path: Any, save_id: str | None = None) -> None:
    """Recompute the seal of a session file edited with plain h5py (keeps its save id)."""
    with open(path, "r+b") as fh:
        data = bytearray(fh.read())
        if save_id is None:
            m = _SEAL_RE.match(bytes(data[len(MAGIC):USERBLOCK]))
            save_id = m.group(3).decode() if m and data.startswith(MAGIC) else "0" * 32
        seal(data, save_id)
        fh.seek(0)
        fh.write(data[:USERBLOCK])


def check_seal(data: bytes | memoryview, where: str) -> str | None:
    """Verify the seal of a whole file image; returns its save id (None for an unsealed file)."""
    data = memoryview(data).cast("B")  # slices below must not copy the whole file
    head = bytes(data[:USERBLOCK])
    if head.startswith(HDF5_SIGNATURE):
        return None
    if not head.startswith(MAGIC):
        raise SessionError(f"{where} is not a teach_app session file (it starts with neither the "
                           "session header nor the HDF5 signature).")
    m = _SEAL_RE.match(head, len(MAGIC))
    if not m or head[m.end():].strip(b"\0"):
        raise SessionError(f"{where} has a damaged header; restore it from its .bak file.")
    size = int(m.group(2))
    if size != len(data):
        raise SessionError(f"{where} is {len(data)} bytes long but was written with {size} bytes: "
                           "it is truncated or was appended to; restore it from its .bak file.")
    if zlib.crc32(data[USERBLOCK:]) != int(m.group(1), 16):
        raise SessionError(f"{where} fails its checksum: its content was damaged after it was "
                           "written; restore it from its .bak file.")
    return m.group(3).decode()


def header_save_id(path: Any) -> str | None:
    """The save id in a file's header without reading the rest (None if absent/unsealed)."""
    try:  # non-blocking, and only a regular file: the path may name a FIFO or a device
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        return None
    try:
        head = os.read(fd, USERBLOCK) if stat.S_ISREG(os.fstat(fd).st_mode) else b""
    except OSError:
        return None
    finally:
        os.close(fd)
    m = _SEAL_RE.match(head, len(MAGIC)) if head.startswith(MAGIC) else None
    return m.group(3).decode() if m else None


# --------------------------------------------------------------------------------------------
# Writing

def _columns(demo: Demonstration) -> list[str]:
    cols = ["t"]
    for e in demo.poses:
        cols += [f"effector/{e}/{c}" for c in POSE_FIELDS]
    return cols + [f"joint/{j}" for j in demo.joints]


def _write_demo(group: h5py.Group, key: str, demo: Demonstration) -> None:
    n = demo.t.shape[0]
    block = np.empty((n, 1 + 7 * len(demo.poses) + len(demo.joints)))
    block[:, 0] = demo.t
    for i, pose in enumerate(demo.poses.values()):
        block[:, 1 + 7 * i:8 + 7 * i] = pose
    if demo.joints:
        block[:, 1 + 7 * len(demo.poses):] = np.stack(list(demo.joints.values()), axis=1)
    ds = group.create_dataset(key, data=block)
    ds.attrs["columns"] = json.dumps(_columns(demo))
    ds.attrs["name"] = demo.name
    ds.attrs["source"] = demo.source
    ds.attrs["enabled"] = np.uint8(demo.enabled)
    ds.attrs["uid"] = demo.uid
    ds.attrs["landmark_names"] = json.dumps(list(demo.landmarks))
    ds.attrs["landmark_poses"] = (np.stack(list(demo.landmarks.values())) if demo.landmarks
                                  else np.zeros((0, 7)))


def _write_text(group: h5py.Group, key: str, text: str) -> None:
    group.create_dataset(key, data=text, dtype=STR)


def write_sections(f: h5py.File, session: Session, sections: set[str]) -> None:
    """Write the small sections ("meta", "models", "reproductions") of a validated session."""
    if "meta" in sections:
        f.attrs["robot"] = session.robot
        f.attrs["created"] = session.created
        _write_text(f, "notes", session.notes)
        lm = f.create_group("landmarks", track_order=True)
        lm.attrs["names"] = json.dumps(list(session.landmarks))
        for name, pose in session.landmarks.items():
            lm.create_dataset(name, data=pose)
    if "models" in sections:
        mg = f.create_group("models", track_order=True)
        mg.attrs["frames"] = json.dumps(list(session.models))
        for frame, model in session.models.items():
            g = mg.create_group(frame)
            for key in ("priors", "trans", "means", "covs", "finals", "ends", "goal_mean", "goal_cov"):
                if getattr(model, key) is not None:  # finals, ends and a goal may be unknown
                    g.create_dataset(key, data=getattr(model, key))
            _write_text(g, "settings", json.dumps(model.settings))
    if "reproductions" in sections:
        rg = f.create_group("reproductions")
        rg.attrs["count"] = len(session.reproductions)
        for i, rep in enumerate(session.reproductions):
            g = rg.create_group(f"{i:04d}")
            g.attrs["name"] = rep.name
            g.create_dataset("t", data=rep.t)
            g.create_dataset("x", data=rep.x)
            g.create_dataset("joints", data=np.stack(list(rep.joints.values()), axis=1)
                             if rep.joints else np.zeros((rep.t.shape[0], 0)))
            g["joints"].attrs["joint_names"] = json.dumps(list(rep.joints))
            g.create_dataset("start", data=np.zeros(0) if rep.start is None else rep.start)
            _write_text(g, "settings", json.dumps(rep.settings))


def to_image(session: Session, save_id: str, *, kind: str = "session",
             demos: list[Demonstration] | None = None, sections: set[str] | None = None,
             journal: dict[str, Any] | None = None) -> memoryview:
    """The sealed HDF5 image of a *validated* session (or of one journal entry)."""
    bio = io.BytesIO()
    with h5py.File(bio, "w", userblock_size=USERBLOCK, track_order=True) as f:
        f.attrs["format"] = FORMAT
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["kind"] = kind
        f.attrs["robot"] = session.robot
        f.attrs["modified"] = session.modified
        f.attrs["app_version"] = teach_app.__version__
        write_sections(f, session, {"meta", "models", "reproductions"} if sections is None else sections)
        dg = f.create_group("demos")
        demos = session.demonstrations if demos is None else demos
        dg.attrs["count"] = len(demos)
        for i, demo in enumerate(demos):
            _write_demo(dg, f"{i:04d}", demo)
        if journal is not None:
            f.attrs["base_id"] = journal["base_id"]
            f.attrs["seq"] = journal["seq"]
            f.attrs["sections"] = json.dumps(sorted(sections or ()))
            _write_text(f, "manifest", json.dumps(journal["manifest"]))
    buf = bio.getbuffer()
    seal(buf, save_id)
    return buf
