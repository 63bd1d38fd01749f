"""Where teach_app's files are: the robots, the example sessions, the page's static files and the
user's own sessions folder.

The repository keeps ``robots/``, ``sessions/`` and ``static/`` at its top level. A wheel (and an
install from the sdist) carries them inside the package as ``teach_app/_data/<folder>``:
``setup.py`` copies them there when it builds, and they are found here through
:mod:`importlib.resources`. Run from a checkout (an editable install, or ``PYTHONPATH`` set to the
checkout) the package has no ``_data`` folder and the checkout's own folders are read in place.

The shipped example sessions are read-only package data. New work goes to a sessions folder the
user owns: ``--sessions-dir`` when given, else :func:`default_sessions_dir`
(``$XDG_DATA_HOME/teach_app/sessions``, by default ``~/.local/share/teach_app/sessions``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from importlib import resources
from pathlib import Path

__all__ = [
    "CHECKOUT", "DATA_FOLDERS", "DATA_ROOT", "MissingDataError", "PACKAGE_DATA", "PACKAGE_DIR", "ROBOTS_DIR",
    "SHIPPED_SESSIONS_DIR", "STATIC_DIR", "check_sessions_dir", "default_sessions_dir", "is_shipped", "require",
    "user_data_dir",
]

#: The repository's top-level data folders that a build puts into the package.
DATA_FOLDERS = ("robots", "sessions", "static")
#: Their folder inside an installed package (``teach_app/_data/robots``, ...).
PACKAGE_DATA = "_data"


class MissingDataError(FileNotFoundError):
    """A file that teach_app ships (a robot, an example session, a page file) is not where the
    installation should have it; the message names the file and what to do."""


def _package_dir() -> Path:
    root = resources.files("teach_app")
    if not isinstance(root, Path):  # A zip import: placo and h5py need real files.
        raise MissingDataError(f"teach_app is imported from {root}, not from a folder; install it with pip "
                               "(pip install teach_app-<version>-py3-none-any.whl), which unpacks its data files")
    return root


def _checkout(package_dir: Path) -> Path | None:
    root = package_dir.parent
    try:
        project = (root / "pyproject.toml").read_text(encoding="utf-8")
    except OSError:
        return None
    return root if 'name = "teach_app"' in project else None


#: The installed package's folder (``.../site-packages/teach_app`` or ``<checkout>/teach_app``).
PACKAGE_DIR = _package_dir()
#: The source checkout teach_app runs from (the folder holding pyproject.toml), or None when it
#: runs from an installed wheel.
CHECKOUT = _checkout(PACKAGE_DIR)


def _data_root() -> Path:
    packaged = PACKAGE_DIR / PACKAGE_DATA
    if packaged.is_dir() or CHECKOUT is None:
        return packaged
    return CHECKOUT


#: The folder that holds robots/, sessions/ and static/ (``teach_app/_data`` or the checkout).
DATA_ROOT = _data_root()
#: ``robots/<name>/`` with ``robot.urdf`` and ``rig.toml``.
ROBOTS_DIR = DATA_ROOT / "robots"
#: The example sessions shipped with teach_app (read-only: the app never writes here).
SHIPPED_SESSIONS_DIR = DATA_ROOT / "sessions"
#: The page's static files (help text, README images).
STATIC_DIR = DATA_ROOT / "static"


def require(path: str | os.PathLike) -> Path:
    """``path`` if it exists, else :class:`MissingDataError` naming what is missing (relative to
    the data folder, e.g. ``robots/wam/rig.toml``), where it was looked for and what to do."""
    path = Path(path)
    if path.exists():
        return path
    try:
        name = path.relative_to(DATA_ROOT).as_posix()
    except ValueError:
        name = str(path)
    if CHECKOUT is not None and DATA_ROOT == CHECKOUT:
        fix = f"restore it in the checkout {CHECKOUT} (git checkout -- {name})"
    else:
        fix = ("reinstall teach_app from a complete wheel (pip install --force-reinstall teach_app-<version>-"
               "py3-none-any.whl); a wheel built from a checkout carries robots/, sessions/ and static/")
    raise MissingDataError(f"teach_app's data file {name} is missing from this installation "
                           f"(looked for {path}): {fix}")


def user_data_dir(environ: Mapping[str, str] | None = None) -> Path:
    """teach_app's per-user data folder: ``$XDG_DATA_HOME/teach_app``, by default
    ``~/.local/share/teach_app`` (a relative ``XDG_DATA_HOME`` is ignored, as the XDG spec says)."""
    environ = os.environ if environ is None else environ
    base = environ.get("XDG_DATA_HOME", "")
    if not base or not os.path.isabs(base):
        home = environ.get("HOME") or str(Path.home())
        base = os.path.join(home, ".local", "share")
    return Path(base) / "teach_app"


def default_sessions_dir(environ: Mapping[str, str] | None = None) -> Path:
    """Where the server saves and autosaves without ``--sessions-dir``: ``user_data_dir()/sessions``."""
    return user_data_dir(environ) / "sessions"


def _inside(path: Path, folder: Path) -> bool:
    return path.resolve().is_relative_to(folder.resolve())


def is_shipped(path: str | os.PathLike) -> bool:
    """Whether ``path`` is (inside) the shipped example sessions folder or the package itself."""
    path = Path(path).expanduser()
    return _inside(path, SHIPPED_SESSIONS_DIR) or _inside(path, PACKAGE_DIR)


def check_sessions_dir(folder: str | os.PathLike) -> Path:
    """``folder`` resolved, or ValueError when it is the shipped examples' folder or inside the
    package (read-only package data; saves there would be lost on the next install)."""
    path = Path(folder).expanduser().resolve()
    if is_shipped(path):
        raise ValueError(f"{path} holds teach_app's shipped files, which are read-only: pass --sessions-dir "
                         f"with a folder of your own, or leave it out to use {default_sessions_dir()}")
    return path
