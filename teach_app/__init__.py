"""teach_app: robot programming by demonstration in the browser.

Layers, bottom to top (a lower layer never imports a higher one)::

    model/      the paper's mathematics (numpy + scipy only)
    robot/      robots/<name>/ -> placo IK rigs and FK (``teach_app.kinematics`` re-exports it)
    recording   drag events -> uniform-rate demonstrations
    session/    the data model and its HDF5 files
    learning/   training data, the fit, the background worker, the reproduction service
    server/     the viser app
    cli         the ``teach-app`` entry point

``docs/architecture.md`` draws the layers and the data flow.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from pathlib import Path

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

__version__ = "0.1.0"

#: The project's root folder (robots/, sessions/, static/ live there).
ROOT = Path(__file__).resolve().parent.parent
ROBOTS_DIR = ROOT / "robots"
SESSIONS_DIR = ROOT / "sessions"
STATIC_DIR = ROOT / "static"
