"""teach_app: robot programming by demonstration in the browser.

Layers, bottom to top (a lower layer never imports a higher one)::

    model/      the paper's mathematics (numpy + scipy only)
    robot/      robots/<name>/ -> placo IK rigs and FK (``teach_app.kinematics`` re-exports it)
    recording   drag events -> uniform-rate demonstrations
    session/    the data model and its HDF5 files
    learning/   training data, the fit, the background worker, the reproduction service
    server/     the viser app
    cli         the ``teach-app`` entry point
    resources   where robots/, the example sessions, static/ and the user's sessions folder are

``docs/architecture.md`` draws the layers and the data flow.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

#: The BLAS thread-count variables :func:`limit_blas_threads` sets.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads(environ: MutableMapping[str, str] | None = None) -> None:
    """One BLAS thread unless the variable is already set (``environ``: default ``os.environ``).

    The model's work is many small matrix products; a multi-threaded BLAS spends more time
    synchronising its threads on those than computing (measured: Baum-Welch 4x slower on 2
    cores). It only takes effect in a process that has not imported numpy yet, so the
    ``teach-app`` command calls it first thing and the learner sets it for its worker process;
    importing teach_app changes nothing.
    """
    environ = os.environ if environ is None else environ
    for name in BLAS_THREAD_VARIABLES:
        environ.setdefault(name, "1")


#: The version, defined here only (pyproject.toml reads it; ``teach-app --version`` prints it).
__version__ = "0.1.0"

#: The robots one can teach (folders of robots/ whose rig.toml has effectors); the first is the
#: default. Robota, HOAP-3's companion, has none.
ROBOTS: tuple[str, ...] = ("wam", "hoap3")

#: Names that moved to :mod:`teach_app.resources` (the data files are package data now).
_MOVED = {"ROOT": "CHECKOUT", "ROBOTS_DIR": "ROBOTS_DIR", "SESSIONS_DIR": "SHIPPED_SESSIONS_DIR",
          "STATIC_DIR": "STATIC_DIR"}


def __getattr__(name: str):
    if name in _MOVED:
        raise AttributeError(f"teach_app.{name} moved: use teach_app.resources.{_MOVED[name]}")
    raise AttributeError(f"module 'teach_app' has no attribute {name!r}")
