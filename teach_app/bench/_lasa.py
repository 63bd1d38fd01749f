"""Reader for the LASA handwriting dataset (Khansari-Zadeh and Billard, 2011), read in place.

The ``.mat`` files are free for non-commercial academic use only and must not be
redistributed: they are read from a folder given by path (by default ``$TEACH_APP_LASA``, else
``../shared/data/lasa`` beside a checkout, else ``~/.local/share/teach_app/lasa``) and never
copied into the project.

Each file holds ``demos`` (1 x 7 cell array of structs with ``pos (2, 1000)``, ``vel``, ``acc``,
``t (1, 1000)`` seconds and ``dt``) and a file-level average ``dt``. Every shape ends on the
target (0, 0). 26 files are single patterns; the 4 ``Multi_Models_*`` files mix several.
The leading underscore keeps this module out of the benchmark registry.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teach_app import resources

#: The environment variable that points the benchmarks and tests at the dataset's folder.
ENV_VAR = "TEACH_APP_LASA"


def default_path(environ: Mapping[str, str] | None = None) -> Path:
    """``$TEACH_APP_LASA``, else ``../shared/data/lasa`` beside the checkout teach_app runs from,
    else ``lasa`` in the per-user data folder (``~/.local/share/teach_app/lasa``)."""
    environ = os.environ if environ is None else environ
    if environ.get(ENV_VAR):
        return Path(environ[ENV_VAR]).expanduser()
    if resources.CHECKOUT is not None:
        return resources.CHECKOUT.parent / "shared" / "data" / "lasa"
    return resources.user_data_dir(environ) / "lasa"


#: The folder read when none is given (:func:`default_path` at import).
DEFAULT_PATH = default_path()
N_SINGLE_PATTERN = 26
N_DEMOS = 7


@dataclass
class Demo:
    """One LASA demonstration: ``pos (T, 2)`` and ``vel (T, 2)`` (mm, mm/s), ``acc (T, 2)``,
    ``t (T,)`` seconds from 0 at a uniform step ``dt`` seconds."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    t: np.ndarray
    dt: float

    @property
    def data(self) -> np.ndarray:
        """``(T, 4)`` = ``[pos, vel]``, the HMM's position-velocity samples."""
        return np.concatenate([self.pos, self.vel], axis=1)


def _folder(path: str | Path | None) -> Path:
    folder = Path(DEFAULT_PATH if path is None else path)
    if not folder.is_dir():
        raise FileNotFoundError(f"LASA folder {folder} not found: pass the folder holding the "
                                f"dataset's .mat files (--data DIR, or set {ENV_VAR}=DIR)")
    return folder


def shape_names(path: str | Path | None = None) -> list[str]:
    """Every shape in the folder (file stems), sorted."""
    return sorted(p.stem for p in _folder(path).glob("*.mat"))


def single_pattern_shapes(path: str | Path | None = None) -> list[str]:
    """The 26 single-pattern shapes (the ``Multi_Models_*`` files excluded), sorted.

    Raises ``ValueError`` when the folder does not hold exactly 26, so a partial copy is noticed.
    """
    names = [n for n in shape_names(path) if not n.startswith("Multi_Models")]
    if len(names) != N_SINGLE_PATTERN:
        raise ValueError(f"{_folder(path)} holds {len(names)} single-pattern shapes, expected "
                         f"{N_SINGLE_PATTERN}: point to a complete copy of the LASA dataset")
    return names


def load_shape(path: str | Path | None, name: str) -> list[Demo]:
    """The demonstrations of shape ``name`` (e.g. "Angle"), in the file's order."""
    from scipy.io import loadmat  # scipy.io is slow to import; only readers pay for it.

    file = _folder(path) / f"{name}.mat"
    if not file.is_file():
        raise FileNotFoundError(f"no LASA shape {name!r} in {file.parent}; choose one of "
                                f"{', '.join(shape_names(path))}")
    cells = loadmat(file)["demos"].ravel()
    demos = []
    for i, cell in enumerate(cells):
        s = cell[0, 0]
        pos, vel, acc = (np.asarray(s[k], dtype=np.float64).T.copy() for k in ("pos", "vel", "acc"))
        t = np.asarray(s["t"], dtype=np.float64).ravel()
        dt = float(np.asarray(s["dt"]).ravel()[0])
        if not (pos.shape == vel.shape == acc.shape and pos.shape[1] == 2 and len(t) == len(pos)):
            raise ValueError(f"{file.name} demo {i + 1}: unexpected shapes pos {pos.shape}, "
                             f"vel {vel.shape}, t {t.shape}")
        demos.append(Demo(pos, vel, acc, t - t[0], dt))
    return demos


def downsample(demo: Demo, n: int = 100) -> Demo:
    """``n`` samples at evenly spaced times from the first to the *last* sample, inclusive.

    ``pos``, ``vel`` and ``acc`` are linearly interpolated from the file's own values at
    ``t = linspace(0, t[-1], n)``, so the new step is exactly ``t[-1] / (n - 1)``; plain
    ``[::10]`` would keep 100 of 1000 samples but drop the final one, which sits on the target.
    """
    if n < 2:
        raise ValueError(f"n must be at least 2 to keep both ends, got {n}")
    t_new = np.linspace(demo.t[0], demo.t[-1], n)

    def interp(a: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t_new, demo.t, col) for col in a.T], axis=1)

    return Demo(interp(demo.pos), interp(demo.vel), interp(demo.acc), t_new,
                float((demo.t[-1] - demo.t[0]) / (n - 1)))
