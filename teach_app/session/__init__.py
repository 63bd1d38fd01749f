"""Teaching sessions: the demonstration data model and its HDF5 files.

The public names of ``teach_app.session`` (see docs/architecture.md)::

    session = Session.new("wam")
    demo = session.add_demonstration(t, {"racket": poses}, {"wam_j1": q1, ...}, {"ball": pose})
    save_session(session, "sessions/tennis.h5")      # atomic, keeps tennis.h5.bak
    autosave(session, "sessions/tennis.h5")          # cheap journal entry after each change
    session = load_session("sessions/tennis.h5")     # validated; folds the journal in

Split by concern: :mod:`teach_app.session.checks` (validation, ``SessionError``),
:mod:`teach_app.session.data` (dataclasses), :mod:`teach_app.session.h5_write` (the HDF5 layout)
and :mod:`teach_app.session.h5_read` (validating reader, migration),
:mod:`teach_app.session.storage` (atomic save, journal, load), :mod:`teach_app.session.exchange`
(CSV/NPZ import/export, path confinement), :mod:`teach_app.session.compare` (what differs
between two sessions). Every error is a :class:`SessionError` (a ``ValueError``) whose message
names the field and the problem.
"""

from __future__ import annotations

from teach_app.session.checks import SessionError, known_robots, robot_joint_names
from teach_app.session.storage import (
    MAX_UPLOAD_BYTES, autosave, backup_path, clean_temporary_files, journal_dir, load_session,
    save_session, session_from_bytes, session_to_bytes,
)
from teach_app.session.h5_write import SCHEMA_VERSION, seal_file
from teach_app.session.exchange import (
    read_demonstration_csv, read_demonstrations_npz, resolve_session_path,
    write_demonstration_csv, write_demonstrations_npz, write_reproduction_csv,
)
from teach_app.session.data import (
    Demonstration, ModelRecord, Reproduction, Session, demonstration_in_frame,
)
from teach_app.session.compare import session_differences

__all__ = [
    "MAX_UPLOAD_BYTES", "SCHEMA_VERSION", "Demonstration", "ModelRecord", "Reproduction",
    "Session", "SessionError", "autosave", "backup_path", "clean_temporary_files",
    "demonstration_in_frame", "journal_dir", "known_robots", "load_session",
    "read_demonstration_csv", "read_demonstrations_npz", "resolve_session_path",
    "robot_joint_names", "save_session", "seal_file", "session_differences",
    "session_from_bytes", "session_to_bytes", "write_demonstration_csv",
    "write_demonstrations_npz", "write_reproduction_csv",
]
