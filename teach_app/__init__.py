"""teach_app: robot programming by demonstration in the browser.

Layers, bottom to top (a lower layer never imports a higher one)::

    model/      the paper's mathematics (numpy + scipy only)
    kinematics  robots/<name>/ -> placo IK rigs and FK
    recording   drag events -> uniform-rate demonstrations
    session     the data model and its HDF5 files
    learning    background fitting
    server/     the viser app
    cli         the ``teach-app`` entry point
"""

from __future__ import annotations

import os
from pathlib import Path

# The model's work is many small matrix products; a multi-threaded BLAS spends more time
# synchronising its threads on those than computing (measured: Baum-Welch 4x slower on 2
# cores). Takes effect when teach_app is imported before numpy; set the variable to override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

#: The project's root folder (robots/, sessions/, static/ live there).
ROOT = Path(__file__).resolve().parent.parent
ROBOTS_DIR = ROOT / "robots"
SESSIONS_DIR = ROOT / "sessions"
STATIC_DIR = ROOT / "static"
