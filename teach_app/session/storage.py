"""Session files on disk: atomic save with ``.bak``, crash-safe autosave journal, load, bytes.

A full save writes ``.NAME.h5.tmp-<pid>-<rand>`` beside the target, fsyncs it, hard-links the
previous file to ``NAME.h5.bak`` and ``os.replace``-s the new one over ``NAME.h5``: at every
instant the target is a complete file (old or new). The autosave journal ``NAME.h5.journal/``
holds sealed entries ``000001.h5, 000002.h5, ...``, each with only the demonstrations new since
the previous entry, the sections that changed and the full list of demonstrations (order,
names, enabled flags); entries name the save id of the file they extend, so entries left over
by an interrupted fold are recognised as stale. A full save folds the journal and removes it.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py

from teach_app.session.checks import SOURCES, SessionError, check_text, new_uid, now_iso
from teach_app.session.h5_write import check_seal, header_save_id, to_image
from teach_app.session.h5_read import (
    Budget, attr, json_attr, load_json, open_image, parse_session, read_demos, read_sections,
    schema_of, text,
)
from teach_app.session.data import Demonstration, Session, StoreState
from teach_app.session.regular import check_regular, read_regular_file

#: Default limit of :func:`session_from_bytes` (browser uploads).
MAX_UPLOAD_BYTES = 200 * 2**20
#: A temporary file older than this is removed even if its writer's pid is alive (pid reuse).
STALE_TEMP_SECONDS = 3600.0

_LOCKS: dict[str, threading.RLock] = {}
_LOCKS_GUARD = threading.Lock()


def _lock(path: Path) -> threading.RLock:
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(str(path.resolve()), threading.RLock())


def journal_dir(path: str | os.PathLike) -> Path:
    """The autosave journal folder of session file ``path`` (``NAME.h5.journal``)."""
    path = Path(path)
    return path.with_name(path.name + ".journal")


def backup_path(path: str | os.PathLike) -> Path:
    """Where a full save keeps the previous version (``NAME.h5.bak``)."""
    path = Path(path)
    return path.with_name(path.name + ".bak")


def _temp_name(name: str) -> str:
    return f".{name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # we hold the path's lock: a temporary file of ours is a leftover
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def clean_temporary_files(path: str | os.PathLike) -> list[str]:
    """Remove temporary files that an interrupted save/autosave of ``path`` left behind.

    Returns one message per removed file. Files of a writer that is still running are kept.
    """
    path = Path(path)
    patterns = [(path.parent, re.compile(rf"\.{re.escape(path.name)}(?:\.bak)?\.tmp-(\d+)-[0-9a-f]+")),
                (journal_dir(path), re.compile(r"\.\d{6}\.h5\.tmp-(\d+)-[0-9a-f]+"))]
    removed = []
    for folder, pattern in patterns:
        try:
            names = os.listdir(folder)
        except OSError:
            continue
        for name in names:
            m = pattern.fullmatch(name)
            if not m:
                continue
            p = folder / name
            try:
                old = time.time() - p.stat().st_mtime > STALE_TEMP_SECONDS
                if old or not _pid_alive(int(m.group(1))):
                    p.unlink()
                    removed.append(f"removed {p.name}, a temporary file left by an interrupted save.")
            except OSError:
                pass
    return removed


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(path: Path, data: Any) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def _replace_into(folder: Path, final: Path, data: Any) -> None:
    """Write ``data`` to a temporary file in ``folder``, fsync, rename it to ``final``."""
    tmp = folder / _temp_name(final.name)
    try:
        _write_durably(tmp, data)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(folder)


def _backup(path: Path) -> None:
    """Make ``NAME.h5.bak`` the current ``NAME.h5`` without ever removing ``NAME.h5``."""
    if not path.is_file():
        return
    bak = backup_path(path)
    tmp = path.parent / f".{bak.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        try:
            os.link(path, tmp)
        except OSError:  # no hard links on this filesystem: copy instead
            shutil.copyfile(path, tmp)
        os.replace(tmp, bak)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _remove_journal(path: Path) -> None:
    folder = journal_dir(path)
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        p.unlink(missing_ok=True)
    folder.rmdir()


@contextlib.contextmanager
def _disk_errors(path: Path) -> Iterator[None]:
    """Report a failing disk (full, read-only, permissions) as a SessionError."""
    try:
        yield
    except OSError as exc:
        raise SessionError(f"cannot write {path}: {exc.strerror or exc}; free some space or "
                           "save to another folder (the previous file is unchanged).") from exc


def _folder_of(path: Path) -> Path:
    if not path.parent.is_dir():
        raise SessionError(f"cannot save {path.name}: folder {path.parent} does not exist.")
    return path.parent


def save_session(session: Session, path: str | os.PathLike) -> Path:
    """Save ``session`` to ``path`` atomically; the previous file becomes ``NAME.h5.bak``.

    Validates first (SessionError, nothing written), folds and removes the autosave journal,
    removes leftovers of interrupted saves. Updates ``session.modified``/``path``/``store``.
    Raises only SessionError (also for disk errors). The caller must not change the session
    while it is being saved (hold the lock that guards the session).
    """
    path = Path(path)
    with _lock(path):
        folder = _folder_of(path)
        checked = session.validated()
        checked.modified = now_iso()
        save_id = new_uid()
        clean_temporary_files(path)
        image = to_image(checked, save_id)
        with _disk_errors(path):
            _backup(path)
            _replace_into(folder, path, image)
        try:
            _remove_journal(path)
        except OSError:
            pass  # its entries name the previous save: ignored, then removed, by the next load
        session.modified, session.app_version, session.path = checked.modified, checked.app_version, path
        session.store = StoreState(path=path.resolve(), save_id=save_id, robot=session.robot,
                                   uids={d.uid for d in session.demonstrations},
                                   sections=session.section_digests(), token=session.state_token())
        return path


def autosave(session: Session, path: str | os.PathLike) -> str:
    """Store what changed since the last save/autosave of ``session`` to ``path``, cheaply.

    Appends one journal entry holding only the new demonstrations and the changed sections.
    Falls back to a full :func:`save_session` when ``path`` was not saved/loaded by this session
    (or was overwritten since). Returns "journal", "saved" or "unchanged". Raises only
    SessionError.
    """
    path = Path(path)
    with _lock(path):
        st = session.store
        if (st is None or st.path != path.resolve() or st.robot != session.robot
                or header_save_id(path) != st.save_id):
            save_session(session, path)
            return "saved"
        token = session.state_token()
        if token == st.token:
            return "unchanged"
        digests = session.section_digests()
        changed = {k for k, v in digests.items() if st.sections.get(k) != v}
        new = [d for d in session.demonstrations if d.uid not in st.uids]
        part = Session(robot=session.robot, notes=session.notes, created=session.created,
                       modified=now_iso(), landmarks=session.landmarks if "meta" in changed else {},
                       models=session.models if "models" in changed else {},
                       reproductions=session.reproductions if "reproductions" in changed else [],
                       demonstrations=new).validated()
        manifest = [[d.uid, check_text(d.name, f"demonstration {i} 'name'"), bool(d.enabled), d.source]
                    for i, d in enumerate(session.demonstrations)]
        if any(m[3] not in SOURCES for m in manifest):
            raise SessionError("a demonstration 'source' is not one of " + ", ".join(SOURCES) + ".")
        seq = st.seq + 1
        image = to_image(part, new_uid(), kind="journal", demos=part.demonstrations, sections=changed,
                         journal={"base_id": st.save_id, "seq": seq, "manifest": manifest})
        folder = journal_dir(path)
        with _disk_errors(path):
            if not folder.is_dir():
                folder.mkdir()
                _fsync_dir(path.parent)
            clean_temporary_files(path)
            # Entries numbered after ours belong to a history that a damaged entry cut off:
            # they must never be applied after this one.
            for name in os.listdir(folder):
                if re.fullmatch(r"\d{6}\.h5", name) and int(name[:6]) >= seq:
                    (folder / name).unlink(missing_ok=True)
            _replace_into(folder, folder / f"{seq:06d}.h5", image)
        st.seq, st.token, st.sections = seq, token, digests
        st.uids |= {d.uid for d in new}
        session.modified = part.modified
        return "journal"


def _apply_entry(session: Session, pool: dict[str, Demonstration], f: h5py.File, data_len: int,
                 seq: int) -> int:
    """Fold one journal entry into ``session`` (all or nothing); returns new demos count."""
    if attr(f, "robot", "entry") != session.robot:
        raise SessionError(f"names robot {attr(f, 'robot', 'entry')!r}, not {session.robot!r}.")
    budget = Budget(data_len)
    sections = set(json_attr(f, "sections", "entry", list)) & {"meta", "models", "reproductions"}
    scratch = Session(robot=session.robot)
    read_sections(f, scratch, sections, budget)
    demos = read_demos(f, session.robot, budget)
    manifest = load_json(text(f, "manifest", "entry 'manifest'", budget), "entry 'manifest'", list)
    known = pool | {d.uid: d for d in demos}
    order = []
    for item in manifest:
        if (not isinstance(item, list) or len(item) != 4 or item[0] not in known
                or not isinstance(item[1], str) or not isinstance(item[2], bool) or item[3] not in SOURCES):
            raise SessionError("its 'manifest' names an unknown demonstration or is malformed.")
        order.append(item)
    if len({m[0] for m in order}) != len(order):
        raise SessionError("its 'manifest' repeats a demonstration.")
    pool.update((d.uid, d) for d in demos)
    session.demonstrations = []
    for uid, name, enabled, source in order:
        demo = pool[uid]
        demo.name, demo.enabled, demo.source = name, enabled, source
        session.demonstrations.append(demo)
    if "meta" in sections:
        session.notes, session.created, session.landmarks = scratch.notes, scratch.created, scratch.landmarks
    if "models" in sections:
        session.models = scratch.models
    if "reproductions" in sections:
        session.reproductions = scratch.reproductions
    session.modified = attr(f, "modified", "entry")
    return len(demos)


def _fold_journal(session: Session, path: Path, save_id: str | None) -> tuple[int, list[str]]:
    """Apply the journal entries that extend save ``save_id``; returns (last seq, messages)."""
    folder = journal_dir(path)
    try:
        names = sorted(n for n in os.listdir(folder) if re.fullmatch(r"\d{6}\.h5", n))
    except OSError:
        return 0, []
    pool = {d.uid: d for d in session.demonstrations}
    seq, applied, new_demos, stale, messages = 0, 0, 0, 0, []
    for name in names:
        entry = folder / name
        try:
            data = read_regular_file(entry, what="autosave entry")
            check_seal(data, name)
            with open_image(data) as f:
                if attr(f, "kind", "entry") != "journal":
                    raise SessionError("is not a journal entry.")
                schema_of(f)
                if attr(f, "base_id", "entry") != save_id:
                    stale += 1
                    entry.unlink(missing_ok=True)
                    continue
                if attr(f, "seq", "entry", int) != seq + 1 or int(name[:6]) != seq + 1:
                    raise SessionError(f"follows entry {seq:06d} out of sequence.")
                new_demos += _apply_entry(session, pool, f, len(data), seq + 1)
            seq += 1
            applied += 1
        except Exception as exc:
            messages.append(f"autosave entry {name} could not be used ({exc}); work saved in it "
                            "and after it is not recovered.")
            break
    if stale:
        messages.append(f"removed {stale} autosave entries already folded into {path.name}.")
    if applied:
        session.recovered_from_autosave = True
        messages.insert(0, f"recovered {applied} autosave(s) newer than {path.name} "
                           f"({new_demos} new demonstration(s)); save the session to keep them in the file.")
    return seq, messages


def load_session(path: str | os.PathLike) -> Session:
    """Load, validate and return the session in ``path``, folding in its autosave journal.

    Raises only :class:`SessionError` (one sentence: the field and the problem). Only a
    regular file is opened (a FIFO, device or folder is refused before opening it). Removes
    temporary files of interrupted saves. ``session.recovered`` lists what was recovered or
    cleaned; ``session.recovered_from_autosave`` is True if the journal held newer work.
    """
    path = Path(path)
    with _lock(path):
        if not os.path.exists(path):
            hint = f"; its backup {backup_path(path).name} exists" if path.name and backup_path(path).is_file() else ""
            raise SessionError(f"there is no session file {path}{hint}.")
        check_regular(path, "session file")  # FIFOs, devices, folders: refused before opening
        messages = clean_temporary_files(path)
        data = read_regular_file(path, what="session file")
        session, save_id = parse_session(data, path.name)
        seq, journal_messages = _fold_journal(session, path, save_id)
        session.path = path
        session.recovered = messages + journal_messages
        session.store = StoreState(path=path.resolve(), save_id=save_id or "", robot=session.robot,
                                   seq=seq, uids={d.uid for d in session.demonstrations},
                                   sections=session.section_digests(), token=session.state_token())
        return session


def session_to_bytes(session: Session) -> bytes:
    """The session as the bytes of a session file (for a browser download)."""
    checked = session.validated()
    checked.modified = session.modified or now_iso()
    return bytes(to_image(checked, new_uid()))


def session_from_bytes(data: bytes | bytearray | memoryview, *, max_bytes: int = MAX_UPLOAD_BYTES,
                       name: str = "the uploaded file") -> Session:
    """A validated session from the bytes of a session file (a browser upload).

    The size is checked against ``max_bytes`` before anything is parsed. Raises SessionError.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise SessionError(f"{name} must be bytes, not {type(data).__name__}.")
    size = memoryview(data).nbytes
    if size > max_bytes:
        raise SessionError(f"{name} is {size / 2**20:.1f} MB; the upload limit is "
                           f"{max_bytes / 2**20:.0f} MB: remove demonstrations or load it from disk.")
    session, _ = parse_session(data if isinstance(data, (bytes, bytearray)) else memoryview(data).cast("B"), name)
    return session
