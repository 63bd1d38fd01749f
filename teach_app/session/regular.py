"""Reading files that must be regular files: session files, journal entries, imports.

A path can name a FIFO (reading it blocks until some writer appears, for ever), a device
(``/dev/zero`` never ends; opening some devices has effects), a folder or a symlink to any
of these. :func:`read_regular_file` looks at the path with ``os.stat`` *before* opening it,
opens it non-blocking, checks the opened file again with ``os.fstat`` (the path may have been
swapped in between) and reads at most the size it had, so nothing but a regular file of
bounded size is ever read.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from teach_app.session.checks import SessionError

#: The largest session file read from disk (4 GiB): a bigger one is refused before reading.
MAX_FILE_BYTES = 4 * 2**30

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def kind_of(mode: int) -> str:
    """``"a folder"``, ``"a FIFO (named pipe)"``, ... for an ``st_mode`` that is no regular file."""
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def check_regular(path: str | os.PathLike, what: str = "file") -> os.stat_result:
    """``os.stat(path)`` if ``path`` is a regular file (symlinks followed), else SessionError."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise SessionError(f"there is no {what} {path}.") from None
    except OSError as exc:
        raise SessionError(f"cannot read {what} {path}: {exc.strerror or exc}.") from None
    if not stat.S_ISREG(st.st_mode):
        raise SessionError(f"{what} {path} is {kind_of(st.st_mode)}, not a regular file; "
                           "give the path of a file.")
    return st


def read_regular_file(path: str | os.PathLike, *, max_bytes: int = MAX_FILE_BYTES,
                      what: str = "file") -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them.

    Raises :class:`SessionError` (one sentence) for a missing path, a folder, FIFO, device or
    socket (checked before opening and again on the open file), a file larger than
    ``max_bytes`` and read errors. ``FileNotFoundError`` is reported as "there is no ...".
    """
    path = Path(path)
    st = check_regular(path, what)
    if st.st_size > max_bytes:
        raise SessionError(f"{what} {path} is {st.st_size / 2**20:.0f} MB; the limit is "
                           f"{max_bytes / 2**20:.0f} MB.")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise SessionError(f"cannot read {what} {path}: {exc.strerror or exc}.") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # swapped for something else after the check
            raise SessionError(f"{what} {path} is {kind_of(st.st_mode)}, not a regular file; "
                               "give the path of a file.")
        if st.st_size > max_bytes:
            raise SessionError(f"{what} {path} is {st.st_size / 2**20:.0f} MB; the limit is "
                               f"{max_bytes / 2**20:.0f} MB.")
        parts, left = [], st.st_size
        while left > 0:
            part = os.read(fd, min(left, 2**30))
            if not part:
                break  # the file shrank while we read it: keep what is there (the seal decides)
            parts.append(part)
            left -= len(part)
        return parts[0] if len(parts) == 1 else b"".join(parts)
    except OSError as exc:
        raise SessionError(f"cannot read {what} {path}: {exc.strerror or exc}.") from None
    finally:
        os.close(fd)
