"""Where the server's sessions live: the sessions folder, examples, saves and autosaves.

The sessions folder is the user's own: ``--sessions-dir``, else the per-user data folder
(:func:`teach_app.resources.default_sessions_dir`); it is never the shipped examples' folder or
inside the package. Whether a file is an example is told by where it is, never by its name: a
session opened from the package's example sessions (:data:`SHIPPED_SESSIONS_DIR`) or from the
generated examples' folder (``<sessions folder>/.examples``) is a template: saving or autosaving
never writes into it; the first autosave of a session without a file of its own creates
``<robot>-<date>-<time>.h5`` in the sessions folder. A file of the user's own keeps its name
whatever it is (``hoap3_feeding.h5`` saved in the sessions folder is the user's session), and
the list shows the examples apart (``hoap3_feeding (example)``), so both can be opened.

A session is never overwritten by surprise. It is known by its robot and its creation time
(``created``, to the microsecond, stored in every session file: the session's id); a template
becomes a new session when it is opened. :meth:`SessionStore.save` refuses, with
:class:`SaveConflict`, to replace a file that holds another session (another robot, another
id, or something unreadable) unless ``replace=True`` (the page asks the person first), and an
autosave whose file now holds another session goes to a new file instead.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import h5py

from teach_app.resources import SHIPPED_SESSIONS_DIR, check_sessions_dir, default_sessions_dir, is_shipped
from teach_app.session import (
    Session, SessionError, autosave, load_session, resolve_session_path, save_session,
    session_from_bytes, session_to_bytes,
)
from teach_app.session.checks import now_iso
from teach_app.session.h5_read import open_image
from teach_app.session.h5_write import header_save_id

#: Example sessions shipped per robot (by the experiments) in :data:`SHIPPED_SESSIONS_DIR`, in
#: this order; the first that loads is opened.
SHIPPED_EXAMPLES = {"wam": ("wam_strokes.h5",), "hoap3": ("hoap3_feeding.h5", "feeding.h5")}
#: How the sessions list names a shipped example (``"<stem> (example)"``): parentheses are not
#: allowed in a session name, so no file of the user's can be listed so.
EXAMPLE_LABEL = "{} (example)"
#: The generated examples' folder inside the sessions folder (hidden: not listed).
GENERATED_EXAMPLES = ".examples"


@dataclass(frozen=True)
class StoredSession:
    """What a session file holds, read from its header: ``robot``, ``created`` (the session's
    id), the number of demonstrations and when it was last written (ISO 8601 text)."""

    robot: str
    created: str
    n_demonstrations: int
    modified: str

    def describe(self) -> str:
        return (f"a {self.robot} session with {self.n_demonstrations} demonstration"
                f"{'s' if self.n_demonstrations != 1 else ''}, saved {self.modified[:16].replace('T', ' ')}")


def stored_session(path: Path) -> StoredSession | None:
    """The header of the session file ``path``; None when it cannot be read as one (the file
    is inspected as every session file is before anything of it is read)."""
    if not path.is_file():  # a folder, a FIFO, a device: no session (and never read)
        return None
    try:
        with open_image(path.read_bytes()) as f:
            attrs = f.attrs
            demos = f.get("demos")
            count = int(demos.attrs.get("count", len(demos))) if isinstance(demos, h5py.Group) else 0
            return StoredSession(str(attrs["robot"]), str(attrs["created"]), count, str(attrs.get("modified", "")))
    except Exception:  # damaged, not HDF5, not a session: then it is not this session either
        return None


def same_session(session: Session, stored: StoredSession | None) -> bool:
    """True when ``stored`` is ``session`` (same robot, same id)."""
    return stored is not None and (stored.robot, stored.created) == (session.robot, session.created)


class SaveConflict(ValueError):
    """A save would replace ``path``, which holds another session (``stored``; None when the
    file is not a readable session). Save again with ``replace=True`` to replace it."""

    def __init__(self, path: Path, stored: StoredSession | None) -> None:
        self.path, self.stored = path, stored
        what = stored.describe() if stored is not None else "a file that is not a readable session"
        super().__init__(f"{path.name} holds another session ({what}); replace it, or choose another name.")


class SessionStore:
    """Session files of one server.

    Args:
        sessions_dir: folder for saves, autosaves and the generated example sessions (default
            the per-user folder; ValueError for the shipped examples' folder).
    """

    def __init__(self, sessions_dir: str | Path | None = None) -> None:
        self.sessions_dir = check_sessions_dir(default_sessions_dir() if sessions_dir is None else sessions_dir)
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        #: Where the generated example sessions are kept (templates, as the shipped ones).
        self.examples_dir = self.sessions_dir / GENERATED_EXAMPLES
        # session -> the file it saves/autosaves to; weak: a dropped session takes its entry along
        self._files: weakref.WeakKeyDictionary[Session, Path] = weakref.WeakKeyDictionary()
        self._names: weakref.WeakKeyDictionary[Session, str] = weakref.WeakKeyDictionary()

    def file_of(self, session: Session) -> Path | None:
        """The file ``session`` saves and autosaves to (None until it has one)."""
        return self._files.get(session)

    def name_of(self, session: Session) -> str:
        """The session's own name: its file's stem, else the name it came with (an uploaded
        file's), else "" (a new session, or one made from an example)."""
        path = self.file_of(session)
        return path.stem if path is not None else self._names.get(session, "")

    def _adopt(self, session: Session, path: Path | None, *, template: bool = False) -> Session:
        if template:
            # Made from an example: a new session (its own id), equal to the example until changed.
            session.created = now_iso()
            session.store = None
            session._clean_token = session.state_token()
        elif path is not None:
            self._files[session] = path
        return session

    def new(self, robot: str) -> Session:
        return Session.new(robot)

    def initial(self, robot: str, *, new: bool = False) -> Session:
        """What the app opens on: an empty session (``new``), else the robot's example."""
        if new:
            return self.new(robot)
        from teach_app.server.example import example_session_path

        for shipped in (SHIPPED_SESSIONS_DIR / name for name in SHIPPED_EXAMPLES.get(robot, ())):
            if shipped.is_file():
                try:
                    return self._adopt(load_session(shipped), shipped, template=True)
                except SessionError as exc:
                    print(f"teach-app: ignoring the example {shipped}: {exc}")
        if SHIPPED_EXAMPLES.get(robot):
            print(f"teach-app: the example session {SHIPPED_EXAMPLES[robot][0]} is missing from this installation "
                  f"(not in {SHIPPED_SESSIONS_DIR}); opening a generated example instead")
        self.examples_dir.mkdir(exist_ok=True)
        path = example_session_path(robot, self.examples_dir)
        return self._adopt(load_session(path), path, template=True)

    def is_template(self, path: Path) -> bool:
        """Whether the session file ``path`` is an example (opened as a new session, never
        written): it lies in the package's data or in the generated examples' folder."""
        return is_shipped(path) or path.resolve().is_relative_to(self.examples_dir.resolve())

    def load(self, name_or_path: str | Path) -> Session:
        """Load a session file: a path, a name in the sessions folder, or a shipped example by
        its list label (``"hoap3_feeding (example)"``) or by its name when the sessions folder
        has no file of that name. Raises SessionError."""
        text = str(name_or_path)
        path = Path(text).expanduser()
        example = self._example_of(text)
        # A path (typed on the command line, given by a script: trusted) is loaded as it is, so a
        # missing file or a FIFO is reported as such; only a plain name is looked up here.
        is_path = example is None and (path.is_absolute() or "/" in text or path.exists())
        if example is not None:
            path = example
        elif not is_path:
            path = resolve_session_path(self.sessions_dir, text)
            if not path.is_file() and path.name in self._examples():
                path = SHIPPED_SESSIONS_DIR / path.name
        if not is_path and not path.is_file():
            raise SessionError(f"there is no session file {path}; choose one of {self.list()}.")
        session = load_session(path)
        return self._adopt(session, path.resolve(), template=self.is_template(path))

    def load_listed(self, name: str) -> Session:
        """Load the session ``name`` only if :meth:`list` lists it now (what a browser tab may
        open: never a path, never a file outside the sessions folder or the shipped examples).
        Raises SessionError."""
        if not isinstance(name, str) or name not in self.list():
            shown = repr(name)[:80]
            raise SessionError(f"{shown} is not a session in the sessions folder; choose one listed "
                               "under Saved sessions.")
        return self.load(self._example_of(name) or self.sessions_dir / f"{name}.h5")

    def target(self, session: Session, name: str | None = None) -> Path:
        """The file :meth:`save` would write: ``sessions_dir/<name>.h5``, or the session's own."""
        if name:
            return resolve_session_path(self.sessions_dir, name)
        return self.file_of(session) or self._untitled(session)

    def conflict(self, session: Session, path: Path) -> SaveConflict | None:
        """Why saving ``session`` to ``path`` needs the person's yes (None: it does not)."""
        if not path.exists():
            return None
        store = session.store
        if store is not None and store.path == path.resolve() and header_save_id(path) == store.save_id:
            return None  # this session wrote the file last (every autosave asks): no need to read it
        stored = stored_session(path)
        return None if same_session(session, stored) else SaveConflict(path, stored)

    def save(self, session: Session, name: str | None = None, *, replace: bool = False) -> Path:
        """Save atomically to ``sessions_dir/<name>.h5`` (default: the session's own file).

        Raises :class:`SaveConflict` (nothing written) when that file holds another session,
        unless ``replace``; then the other session stays in ``<name>.h5.bak``."""
        path = self.target(session, name)
        if not replace:
            conflict = self.conflict(session, path)
            if conflict is not None:
                raise conflict
        save_session(session, path)
        self._files[session] = path
        return path

    def autosave(self, session: Session) -> Path:
        """Cheap journal entry into the session's file (creating it on first use); when that
        file holds another session now, into a new file."""
        path = self.file_of(session)
        if path is None or self.conflict(session, path) is not None:
            path = self._untitled(session)
        autosave(session, path)
        self._files[session] = path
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

    def from_bytes(self, data: bytes, filename: str = "") -> Session:
        """An uploaded session; its own name is the file's (``my strokes.h5`` -> "my strokes")."""
        session = session_from_bytes(data)
        stem = Path(filename).stem if filename else ""
        if stem:
            self._names[session] = stem
        return session

    def download_name(self, session: Session) -> str:
        path = self.file_of(session)
        return path.name if path is not None else f"{session.robot}-session.h5"

    def list(self) -> list[str]:
        """Names (without .h5) of the session files in the sessions folder, newest first
        (regular files, or symlinks to files inside the folder), then the shipped examples as
        ``"<name> (example)"`` (a file of the user's with an example's name is listed as the
        user's, and the example beside it)."""
        files = [p for p in self.sessions_dir.glob("*.h5") if p.is_file() and not p.name.startswith(".")
                 and p.resolve().is_relative_to(self.sessions_dir)]  # no symlinks out of the folder
        files.sort(key=lambda p: p.stat().st_mtime, reverse=True)
        return [p.stem for p in files] + [EXAMPLE_LABEL.format(Path(name).stem) for name in self._examples()]

    @staticmethod
    def _examples() -> list[str]:
        """File names of the shipped examples present in this installation."""
        return [name for names in SHIPPED_EXAMPLES.values() for name in names
                if (SHIPPED_SESSIONS_DIR / name).is_file()]

    @classmethod
    def _example_of(cls, label: str) -> Path | None:
        """The shipped example a list label ``"<name> (example)"`` names, else None."""
        for name in cls._examples():
            if label == EXAMPLE_LABEL.format(Path(name).stem):
                return SHIPPED_SESSIONS_DIR / name
        return None
