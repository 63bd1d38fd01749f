"""Where the data files are (checkout vs installed package), the user's sessions folder, the
missing-file error, the build step's file list and ``teach-app --version``."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import teach_app
from teach_app import resources
from teach_app.resources import (
    MissingDataError, ROBOTS_DIR, SHIPPED_SESSIONS_DIR, STATIC_DIR, check_sessions_dir, default_sessions_dir,
    require, user_data_dir,
)
from teach_app.server import store as store_module
from teach_app.server.store import SHIPPED_EXAMPLES, SessionStore
from teach_app.session import autosave, load_session

CHECKOUT = Path(__file__).resolve().parent.parent


def _setup_module():
    spec = importlib.util.spec_from_file_location("teach_app_setup", CHECKOUT / "setup.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # Its setup() runs only as __main__ (as the build runs it).
    return module


def test_a_checkout_reads_its_top_level_folders():
    assert resources.CHECKOUT == CHECKOUT and resources.DATA_ROOT == CHECKOUT
    assert ROBOTS_DIR == CHECKOUT / "robots" and STATIC_DIR == CHECKOUT / "static"
    assert SHIPPED_SESSIONS_DIR == CHECKOUT / "sessions"
    assert {"wam", "hoap3", "robota"} <= {p.parent.name for p in ROBOTS_DIR.glob("*/rig.toml")}
    for names in SHIPPED_EXAMPLES.values():
        assert (SHIPPED_SESSIONS_DIR / names[0]).is_file()
    assert (STATIC_DIR / "help.md").is_file()


def test_missing_data_names_the_file_and_what_to_do():
    assert require(ROBOTS_DIR / "wam" / "rig.toml") == ROBOTS_DIR / "wam" / "rig.toml"
    with pytest.raises(MissingDataError, match=r"data file robots/puma/rig\.toml is missing from this installation"):
        require(ROBOTS_DIR / "puma" / "rig.toml")
    with pytest.raises(FileNotFoundError, match="git checkout -- static/nothing.md"):
        require(STATIC_DIR / "nothing.md")


def test_the_per_user_sessions_folder_follows_xdg(tmp_path):
    assert user_data_dir({"XDG_DATA_HOME": str(tmp_path), "HOME": "/nowhere"}) == tmp_path / "teach_app"
    assert default_sessions_dir({"HOME": str(tmp_path)}) == tmp_path / ".local/share/teach_app/sessions"
    # A relative XDG_DATA_HOME is invalid by the spec and ignored.
    assert default_sessions_dir({"XDG_DATA_HOME": "rel", "HOME": str(tmp_path)}) == \
        tmp_path / ".local/share/teach_app/sessions"


def test_the_store_defaults_to_the_user_folder_and_refuses_the_shipped_one(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    store = SessionStore()
    assert store.sessions_dir == tmp_path / "data" / "teach_app" / "sessions" and store.sessions_dir.is_dir()
    for shipped in (SHIPPED_SESSIONS_DIR, resources.PACKAGE_DIR / "sub"):
        with pytest.raises(ValueError, match="read-only: pass --sessions-dir"):
            SessionStore(shipped)
    assert check_sessions_dir(tmp_path) == tmp_path.resolve()


def test_a_shipped_example_opens_by_name_as_a_template_and_is_never_written(tmp_path):
    store = SessionStore(tmp_path)
    name = SHIPPED_EXAMPLES["hoap3"][0]
    stem, label = Path(name).stem, f"{Path(name).stem} (example)"
    before = (SHIPPED_SESSIONS_DIR / name).read_bytes()
    assert label in store.list() and stem not in store.list()  # listed as an example, not in the folder
    for session in (store.load(stem), store.load_listed(label)):
        assert store.file_of(session) is None                  # a template: no file of its own
    session.notes = "changed"
    own = store.autosave(session)
    assert own.parent == tmp_path.resolve() and own.name.startswith("hoap3-")
    assert load_session(own).notes == "changed"
    assert (SHIPPED_SESSIONS_DIR / name).read_bytes() == before
    assert not (SHIPPED_SESSIONS_DIR / (name + ".journal")).exists()


def test_a_users_file_named_like_an_example_is_the_users(tmp_path):
    """Told apart by where the file is (the package's data), never by its name."""
    store = SessionStore(tmp_path)
    name = SHIPPED_EXAMPLES["hoap3"][0]
    stem, label = Path(name).stem, f"{Path(name).stem} (example)"
    session = store.load_listed(label)
    session.notes = "mine"
    path = store.save(session, stem)                           # saved as hoap3_feeding.h5
    assert path == tmp_path.resolve() / name and store.file_of(session) == path
    assert store.list()[0] == stem and label in store.list()    # both listed, apart
    mine = store.load_listed(stem)
    assert store.file_of(mine) == path and mine.notes == "mine" and mine.created == session.created
    mine.notes = "mine, changed"
    assert store.autosave(mine) == path and store.save(mine) == path  # written into the user's file
    assert load_session(path).notes == "mine, changed"
    assert store.initial("hoap3").notes != "mine, changed"    # the app still opens on the shipped one
    example = store.load_listed(label)
    assert store.file_of(example) is None and example.created != mine.created
    # A user's example_<robot>.h5 is the user's too.
    (tmp_path / "example_hoap3.h5").write_bytes(path.read_bytes())
    assert store.file_of(store.load("example_hoap3")) == tmp_path.resolve() / "example_hoap3.h5"


def test_a_generated_example_is_known_by_its_folder(tmp_path, monkeypatch):
    monkeypatch.setitem(store_module.SHIPPED_EXAMPLES, "wam", ("not_shipped.h5",))
    store = SessionStore(tmp_path)
    session = store.initial("wam")  # the shipped one is missing: a generated example
    generated = tmp_path.resolve() / ".examples" / "example_wam.h5"
    assert generated.is_file() and store.file_of(session) is None and len(session.demonstrations) == 3
    assert store.is_template(generated) and not any(name.startswith("example") for name in store.list())
    assert store.file_of(store.load(str(generated))) is None


def test_the_cli_refuses_the_shipped_folder_as_sessions_dir():
    proc = subprocess.run([sys.executable, "-m", "teach_app", "--new", "--sessions-dir", str(SHIPPED_SESSIONS_DIR)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "read-only" in proc.stdout, proc.stdout + proc.stderr


def test_version_is_defined_once_and_printed(tmp_path):
    project = tomllib.loads((CHECKOUT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "teach_app.__version__"}
    proc = subprocess.run([sys.executable, "-m", "teach_app", "--version"], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.strip() == f"teach-app {teach_app.__version__}"
    env = {**os.environ, "XDG_DATA_HOME": str(tmp_path / "xdg"), "COLUMNS": "1000"}
    helped = subprocess.run([sys.executable, "-m", "teach_app", "--help"], capture_output=True, text=True,
                            timeout=60, env=env).stdout
    assert str(tmp_path / "xdg" / "teach_app" / "sessions") in " ".join(helped.split())


def test_moved_names_say_where_they_went():
    with pytest.raises(AttributeError, match="teach_app.resources.SHIPPED_SESSIONS_DIR"):
        teach_app.SESSIONS_DIR  # noqa: B018


def test_the_build_ships_the_data_folders_without_what_the_app_left(tmp_path):
    setup = _setup_module()
    assert setup.DATA_FOLDERS == resources.DATA_FOLDERS and setup.PACKAGE_DATA.name == resources.PACKAGE_DATA
    files = {p.as_posix() for p in setup.data_files(CHECKOUT)}
    assert {f"robots/{r}/{f}" for r in ("wam", "hoap3", "robota") for f in ("robot.urdf", "rig.toml")} <= files
    assert {f"sessions/{names[0]}" for names in SHIPPED_EXAMPLES.values()} <= files
    assert "static/help.md" in files
    # A checkout's sessions/ may hold what an app or an interrupted save left: none of it ships.
    for folder in setup.DATA_FOLDERS:
        shutil.copytree(CHECKOUT / folder, tmp_path / folder)
    left = ["wam-20260101-120000.h5", "wam-20260101-120000-2.h5", "mine.h5.bak", "example_wam.h5",
            ".mine.h5.tmp-12-ab", "mine.h5.journal/000001.h5", "notes.txt"]
    for name in left:
        (tmp_path / "sessions" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "sessions" / name).write_bytes(b"x")
    shipped = {p.as_posix() for p in setup.data_files(tmp_path)}
    assert shipped == files
    shutil.rmtree(tmp_path / "static")
    with pytest.raises(SystemExit, match="no files in static"):
        setup.data_files(tmp_path)


def _installed_copy(site: Path, with_data: bool) -> Path:
    """teach_app laid out as a wheel installs it: the package alone, with or without _data."""
    shutil.copytree(CHECKOUT / "teach_app", site / "teach_app", ignore=shutil.ignore_patterns("__pycache__"))
    if with_data:
        for rel in _setup_module().data_files(CHECKOUT):
            dest = site / "teach_app" / resources.PACKAGE_DATA / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(CHECKOUT / rel, dest)
    return site


SCRIPT = """
import sys
from teach_app import resources
from teach_app.robot import load_rig
print(resources.CHECKOUT, resources.ROBOTS_DIR)
try:
    rig = load_rig("wam")
except FileNotFoundError as exc:
    print("missing:", exc)
    sys.exit(3)
print(sorted(rig.effectors), rig.urdf_path)
"""


@pytest.mark.parametrize("with_data", [True, False])
def test_an_installed_package_reads_its_own_data_or_says_what_is_missing(tmp_path, with_data):
    site = _installed_copy(tmp_path / "site", with_data)
    env = {**os.environ, "PYTHONPATH": str(site)}
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=120)
    lines = proc.stdout.splitlines()
    data = site / "teach_app" / "_data"
    assert lines[0] == f"None {data / 'robots'}", proc.stdout + proc.stderr
    if with_data:
        assert proc.returncode == 0 and str(data / "robots" / "wam" / "robot.urdf") in lines[1]
    else:
        assert proc.returncode == 3
        assert "data file robots/wam/rig.toml is missing from this installation" in lines[1]
        assert "reinstall teach_app" in lines[1]
