"""teach_app.session: CSV/NPZ import/export, reproduction joint CSV, path confinement."""

from __future__ import annotations

import csv
import os

import numpy as np
import pytest

from teach_app.bench.session import synthetic_session
from teach_app.session import (
    Reproduction, Session, SessionError, read_demonstration_csv, read_demonstrations_npz,
    resolve_session_path, robot_joint_names, save_session, write_demonstration_csv,
    write_demonstrations_npz, write_reproduction_csv,
)


@pytest.fixture(scope="module")
def session() -> Session:
    return synthetic_session("hoap3", n_demos=3, n_samples=50, seed=9)


def _same_demo(a, b) -> None:
    np.testing.assert_array_equal(a.t, b.t)
    assert list(a.poses) == list(b.poses) and list(a.joints) == list(b.joints)
    assert list(a.landmarks) == list(b.landmarks)
    for attr in ("poses", "joints", "landmarks"):
        for k in getattr(a, attr):
            np.testing.assert_array_equal(getattr(a, attr)[k], getattr(b, attr)[k])


def test_csv_round_trip_is_exact(tmp_path, session):
    demo = session.demonstrations[1]
    path = write_demonstration_csv(demo, tmp_path / "stroke.csv")
    header = path.read_text().splitlines()[1].split(",")
    assert header[0] == "t" and "effector/spoon/qw" in header and "landmark/plate/x" in header
    assert f"joint/{robot_joint_names('hoap3')[0]}" in header
    back = read_demonstration_csv(path, "hoap3")
    _same_demo(demo, back)
    assert back.source == "import" and back.name == "stroke"
    # bytes (an upload) work too, and the session accepts the imported demonstration
    s = Session.new("hoap3")
    s.add(read_demonstration_csv(path.read_bytes(), "hoap3", name="uploaded"))
    assert s.demonstrations[0].name == "uploaded"


def test_csv_with_only_a_pose_and_comments(tmp_path):
    t = np.arange(5) * 0.1
    lines = ["# recorded on the real robot", "t,effector/racket/x,effector/racket/y,effector/racket/z,"
             "effector/racket/qw,effector/racket/qx,effector/racket/qy,effector/racket/qz"]
    lines += [f"{x},{x},0,1,1,0,0,0" for x in t]
    (tmp_path / "real.csv").write_text("\n".join(lines) + "\n")
    demo = read_demonstration_csv(tmp_path / "real.csv", "wam")
    np.testing.assert_allclose(demo.poses["racket"][:, 0], t)
    assert demo.joints == {} and demo.landmarks == {}


@pytest.mark.parametrize("text, message", [
    ("t,effector/racket/x\n0,1\n0.1,1\n", "lacks column"),
    ("t,joint/j1\n0,1\n0.1,1\n", "'poses' must map at least one effector"),
    ("t,elbow\n0,1\n0.1,1\n", "column 'elbow' is not"),
    ("x\n0\n1\n", "column 'x' is not"),
    ("t,effector/racket/x,effector/racket/y,effector/racket/z,effector/racket/qw,effector/racket/qx,"
     "effector/racket/qy,effector/racket/qz\n0,0,0,0,1,0,0,0\n0.1,0,0,0,1,0,zero,0\n", "not 8 numbers"),
    ("t,effector/racket/x,effector/racket/y,effector/racket/z,effector/racket/qw,effector/racket/qx,"
     "effector/racket/qy,effector/racket/qz\n0,0,0,0,1,0,0,0\n0.1,0,0,0,2,0,0,0\n", "not unit length"),
    ("t\n0\n", "header row and at least two rows"),
])
def test_bad_csv_is_rejected_with_a_reason(text, message):
    with pytest.raises(SessionError, match=message):
        read_demonstration_csv(text.encode(), "wam")


def test_csv_joint_names_are_checked_against_the_robot(tmp_path, session):
    path = write_demonstration_csv(session.demonstrations[0], tmp_path / "d.csv")
    with pytest.raises(SessionError, match="which robot 'wam' does not have"):
        read_demonstration_csv(path, "wam")


def test_npz_round_trip_and_single_demo(tmp_path, session):
    path = write_demonstrations_npz(session.demonstrations, tmp_path / "demos.npz")
    back = read_demonstrations_npz(path, "hoap3")
    assert [d.name for d in back] == [d.name for d in session.demonstrations]
    for a, b in zip(session.demonstrations, back):
        _same_demo(a, b)
    d = session.demonstrations[0]
    single = tmp_path / "one.npz"
    np.savez(single, t=d.t, **{f"effector/{e}": p for e, p in d.poses.items()})
    (one,) = read_demonstrations_npz(single, "hoap3")
    np.testing.assert_array_equal(one.t, d.t)
    assert one.name == "one" and list(one.poses) == list(d.poses)
    np.savez(tmp_path / "bad.npz", t=d.t, velocity=d.t)
    with pytest.raises(SessionError, match="key 'velocity'"):
        read_demonstrations_npz(tmp_path / "bad.npz", "hoap3")
    with pytest.raises(SessionError, match="not a readable NPZ"):
        read_demonstrations_npz(b"PK\x03\x04 garbage", "hoap3")
    with pytest.raises(SessionError, match="larger than the 0 MB import limit"):
        read_demonstrations_npz(path, "hoap3", max_bytes=100)


def test_reproduction_joint_csv(tmp_path, session):
    rep = session.reproductions[0]
    joints = list(robot_joint_names("hoap3"))[:3]
    path = write_reproduction_csv(rep, tmp_path / "rep.csv", joints)
    rows = list(csv.reader(path.open()))
    assert rows[0] == ["time"] + joints and len(rows) == 1 + rep.t.shape[0]
    table = np.array(rows[1:], dtype=float)
    np.testing.assert_array_equal(table[:, 0], rep.t)
    np.testing.assert_array_equal(table[:, 2], rep.joints[joints[1]])
    bare = Reproduction("task space only", rep.t, rep.x)
    with pytest.raises(SessionError, match="has no joint trajectory"):
        write_reproduction_csv(bare, tmp_path / "x.csv")


def test_session_paths_are_confined_to_the_sessions_folder(tmp_path, session):
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    assert resolve_session_path(sessions, "tennis") == sessions.resolve() / "tennis.h5"
    assert resolve_session_path(sessions, " my session 2.h5 ") == sessions.resolve() / "my session 2.h5"
    for name, message in [("", "empty"), ("/etc/passwd", "absolute path"), ("~/x", "absolute path"),
                          ("C:\\x", "absolute path"), ("../escape", "'..'"), ("a/../../b", "'..'"),
                          ("sub/dir", "sub-folder"), ("a\\b", "sub-folder"), (".hidden", "not allowed"),
                          ("bad;name", "not allowed"), ("nul\0byte", "not allowed"), ("x" * 101, "not allowed"),
                          ("..", "'..'")]:
        with pytest.raises(SessionError, match=message):
            resolve_session_path(sessions, name)
    outside = tmp_path / "outside.h5"
    save_session(session, outside)
    os.symlink(outside, sessions / "link.h5")
    with pytest.raises(SessionError, match="symlink pointing outside"):
        resolve_session_path(sessions, "link")
    os.symlink(tmp_path, sessions / "j.h5.journal")
    with pytest.raises(SessionError, match="symlink pointing outside"):
        resolve_session_path(sessions, "j")
    inside = save_session(session, sessions / "real.h5")
    os.symlink(inside, sessions / "alias.h5")
    assert resolve_session_path(sessions, "alias") == sessions.resolve() / "alias.h5"
    (sessions / "folder.h5").mkdir()
    with pytest.raises(SessionError, match="not a file"):
        resolve_session_path(sessions, "folder")
    with pytest.raises(ValueError):  # SessionError is a ValueError
        resolve_session_path(sessions, "../x")
