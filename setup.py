"""Build step: the repository's top-level robots/, sessions/ and static/ go into the package.

The checkout keeps them beside ``teach_app/``; a wheel carries them as ``teach_app/_data/<folder>``
(:mod:`teach_app.resources` reads them there). An editable install copies nothing: the checkout's
folders are read in place. Everything else is in pyproject.toml.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
#: Must match teach_app.resources.DATA_FOLDERS and PACKAGE_DATA.
DATA_FOLDERS = ("robots", "sessions", "static")
PACKAGE_DATA = Path("teach_app") / "_data"
#: What a running app or an interrupted save may have left in a checkout's sessions/ (see
#: .gitignore): backups, journals, temporary files, generated examples and autosaves.
_LEFT_BY_THE_APP = re.compile(r"^\.|\.bak$|\.journal$|\.tmp|^example_.*\.h5$|^[a-z0-9]+-\d{8}-\d{6}(-\d+)?\.h5$")


def data_files(root: Path = HERE) -> list[Path]:
    """The files to ship, relative to ``root``: every file under robots/ and static/, and the
    example sessions ``sessions/*.h5`` (not what a running app left there)."""
    files = []
    for folder in DATA_FOLDERS:
        for path in sorted((root / folder).rglob("*")):
            rel = path.relative_to(root)
            if not path.is_file() or any(_LEFT_BY_THE_APP.search(part) or part == "__pycache__"
                                         for part in rel.parts[1:]):
                continue
            if folder == "sessions" and (len(rel.parts) != 2 or path.suffix != ".h5"):
                continue
            files.append(rel)
    missing = [folder for folder in DATA_FOLDERS if not any(f.parts[0] == folder for f in files)]
    if missing:
        raise SystemExit(f"setup.py: no files in {', '.join(missing)} under {root}: a wheel without them "
                         "cannot start (build from a complete checkout or sdist)")
    return files


class BuildPyWithData(build_py):
    """``build_py`` that also copies :func:`data_files` into ``teach_app/_data`` of the build."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        target = Path(self.build_lib) / PACKAGE_DATA
        if target.exists():  # A stale copy of an earlier build must not leak into this one.
            shutil.rmtree(target)
        for rel in data_files():
            dest = target / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(HERE / rel, dest)


if __name__ == "__main__":
    setup(cmdclass={"build_py": BuildPyWithData})
