"""Where the server's sessions live: the sessions folder, examples, saves and autosaves.

The sessions folder is the user's own: ``--sessions-dir``, else the per-user data folder
(:func:`teach_app.resources.default_sessions_dir`); it is never the shipped examples' folder or
inside the package. A session opened from a shipped example (or a generated ``example_*.h5``) is
a template: saving or autosaving never writes into it; the first autosave of a session without a
file of its own creates ``<robot>-<date>-<time>.h5`` in the sessions folder.
"""

from __future__ import annotations

import time
from pathlib import Path

from teach_app.resources import SHIPPED_SESSIONS_DIR, check_sessions_dir, default_sessions_dir, is_shipped
from teach_app.session import (
    Session, SessionError, autosave, load_session, resolve_session_path, save_session,
    session_from_bytes, session_to_bytes,
)

#: Example sessions shipped per robot (by the experiments), looked up in the sessions folders
#: in this order; the first that loads is opened.
SHIPPED_EXAMPLES = {"wam": ("wam_strokes.h5",), "hoap3": ("hoap3_feeding.h5", "feeding.h5")}


class SessionStore:
    """Session files of one server.

    Args:
        sessions_dir: folder for saves, autosaves and the generated example sessions (default
            the per-user folder; ValueError for the shipped examples' folder).
    """

    def __init__(self, sessions_dir: str | Path | None = None) -> None:
        self.sessions_dir = check_sessions_dir(default_sessions_dir() if sessions_dir is None else sessions_dir)
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        self._files: dict[int, Path] = {}  # id(session) -> the file it saves/autosaves to
        self._templates: set[int] = set()

    def file_of(self, session: Session) -> Path | None:
        """The file ``session`` saves and autosaves to (None until it has one)."""
        return self._files.get(id(session))

    def _adopt(self, session: Session, path: Path | None, *, template: bool = False) -> Session:
        if path is not None and not template:
            self._files[id(session)] = path
        return session

    def new(self, robot: str) -> Session:
        return Session.new(robot)

    def initial(self, robot: str, *, new: bool = False) -> Session:
        """What the app opens on: an empty session (``new``), else the robot's example."""
        if new:
            return self.new(robot)
        from teach_app.server.example import example_session_path

        for shipped in (folder / name for folder in (self.sessions_dir, SHIPPED_SESSIONS_DIR)
                        for name in SHIPPED_EXAMPLES.get(robot, ())):
            if shipped.is_file():
                try:
                    return self._adopt(load_session(shipped), shipped, template=True)
                except SessionError as exc:
                    print(f"teach-app: ignoring the example {shipped}: {exc}")
        if SHIPPED_EXAMPLES.get(robot):
            print(f"teach-app: the example session {SHIPPED_EXAMPLES[robot][0]} is missing from this installation "
                  f"(not in {SHIPPED_SESSIONS_DIR}); opening a generated example instead")
        path = example_session_path(robot, self.sessions_dir)
        return self._adopt(load_session(path), path, template=True)

    def load(self, name_or_path: str | Path) -> Session:
        """Load a session file: a path, or a name in the sessions folder or among the shipped
        examples. Raises SessionError."""
        text = str(name_or_path)
        path = Path(text).expanduser()
        # A path (typed on the command line, given by a script: trusted) is loaded as it is, so a
        # missing file or a FIFO is reported as such; only a plain name is looked up here.
        is_path = path.is_absolute() or "/" in text or path.exists()
        if not is_path:
            path = resolve_session_path(self.sessions_dir, text)
            if not path.is_file() and path.name in self._examples():
                path = SHIPPED_SESSIONS_DIR / path.name
        if not is_path and not path.is_file():
            raise SessionError(f"there is no session file {path}; choose one of {self.list()}.")
        session = load_session(path)
        shipped = {name for names in SHIPPED_EXAMPLES.values() for name in names}
        template = path.name in shipped or path.name.startswith("example_") or is_shipped(path)
        return self._adopt(session, path.resolve(), template=template)

    def load_listed(self, name: str) -> Session:
        """Load the session ``name`` only if :meth:`list` lists it now (what a browser tab may
        open: never a path, never a file outside the sessions folder or the shipped examples).
        Raises SessionError."""
        if not isinstance(name, str) or name not in self.list():
            shown = repr(name)[:80]
            raise SessionError(f"{shown} is not a session in the sessions folder; choose one listed "
                               "under Saved sessions.")
        own = self.sessions_dir / f"{name}.h5"
        return self.load(own if own.is_file() else SHIPPED_SESSIONS_DIR / f"{name}.h5")

    def save(self, session: Session, name: str | None = None) -> Path:
        """Save atomically to ``sessions_dir/<name>.h5`` (default: the session's own file)."""
        if name:
            path = resolve_session_path(self.sessions_dir, name)
        else:
            path = self.file_of(session) or self._untitled(session)
        save_session(session, path)
        self._files[id(session)] = path
        return path

    def autosave(self, session: Session) -> Path:
        """Cheap journal entry into the session's file (creating it on first use)."""
        path = self.file_of(session) or self._untitled(session)
        autosave(session, path)
        self._files[id(session)] = path
        return path

    def _untitled(self, session: Session) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = self.sessions_dir / f"{session.robot}-{stamp}.h5"
        n = 2
        while path.exists():
            path = self.sessions_dir / f"{session.robot}-{stamp}-{n}.h5"
            n += 1
        return path

    def to_bytes(self, session: Session) -> bytes:
        return session_to_bytes(session)

    def from_bytes(self, data: bytes) -> Session:
        return session_from_bytes(data)

    def download_name(self, session: Session) -> str:
        path = self.file_of(session)
        return path.name if path is not None else f"{session.robot}-session.h5"

    def list(self) -> list[str]:
        """Names (without .h5) of the session files in the sessions folder, newest first
        (regular files, or symlinks to files inside the folder), then the shipped examples that
        no file of the folder hides."""
        files = [p for p in self.sessions_dir.glob("*.h5") if p.is_file() and not p.name.startswith(".")
                 and p.resolve().is_relative_to(self.sessions_dir)]  # no symlinks out of the folder
        files.sort(key=lambda p: p.stat().st_mtime, reverse=True)
        own = [p.stem for p in files]
        return own + [Path(name).stem for name in self._examples() if Path(name).stem not in own]

    @staticmethod
    def _examples() -> list[str]:
        """File names of the shipped examples present in this installation."""
        return [name for names in SHIPPED_EXAMPLES.values() for name in names
                if (SHIPPED_SESSIONS_DIR / name).is_file()]
