"""teach_app.session: data model, HDF5 round trip, atomic save, autosave journal, migration."""

from __future__ import annotations

import errno
import json
import os

import h5py
import numpy as np
import pytest

from teach_app.bench.session import synthetic_demonstration, synthetic_session, rig_names
from teach_app.poses import pose_to_matrix, matrix_to_pose
from teach_app.session import (
    ModelRecord, Reproduction, Session, SessionError, autosave, backup_path, demonstration_in_frame,
    journal_dir, load_session, robot_joint_names, save_session, session_differences,
    session_from_bytes, session_to_bytes, SCHEMA_VERSION,
)

WAM_JOINTS = robot_joint_names("wam")


@pytest.fixture(scope="module")
def session() -> Session:
    return synthetic_session("wam", n_demos=5, n_samples=80, seed=3)


def new_demo(robot: str = "wam", seed: int = 0, n: int = 80) -> dict:
    effectors, landmarks = rig_names(robot)
    return synthetic_demonstration(np.random.default_rng(seed), n, effectors,
                                   list(robot_joint_names(robot)), landmarks)


def test_urdf_joint_names_are_read_from_the_robot_files():
    assert WAM_JOINTS is not None and len(WAM_JOINTS) == 7
    hoap3 = robot_joint_names("hoap3")
    assert hoap3 is not None and len(hoap3) >= 8
    assert robot_joint_names("nosuchrobot") is None


@pytest.mark.parametrize("robot", ["wam", "hoap3"])
def test_round_trip_is_bit_exact(tmp_path, robot):
    s = synthetic_session(robot, n_demos=4, n_samples=60, seed=1)
    s.rename_demonstration(1, "second — ünïcode")
    s.set_enabled(2, False)
    path = save_session(s, tmp_path / "s.h5")
    loaded = load_session(path)
    assert session_differences(s, loaded) == []
    assert loaded.modified == s.modified and loaded.app_version == s.app_version
    assert [d.name for d in loaded.demonstrations][1] == "second — ünïcode"
    assert [d.enabled for d in loaded.demonstrations] == [True, True, False, True]
    assert loaded.recovered == [] and not loaded.recovered_from_autosave and not loaded.dirty
    d = loaded.demonstrations[0]
    assert d.t.dtype == np.float64 and d.poses[rig_names(robot)[0][0]].shape == (60, 7)
    # Bytes variants (download/upload) give the same session.
    assert session_differences(s, session_from_bytes(session_to_bytes(s))) == []


def test_layout_is_readable_with_plain_h5py(tmp_path, session):
    path = save_session(session, tmp_path / "s.h5")
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == SCHEMA_VERSION and f.attrs["robot"] == "wam"
        ds = f["demos/0000"]
        cols = json.loads(ds.attrs["columns"])
        assert cols[:2] == ["t", "effector/racket/x"] and cols[-1] == f"joint/{WAM_JOINTS[-1]}"
        assert ds.shape == (80, len(cols)) and ds.dtype == np.float64
        np.testing.assert_array_equal(ds[:, 0], session.demonstrations[0].t)
        np.testing.assert_array_equal(f["models/ball/covs"][()], session.models["ball"].covs)
        assert json.loads(f["models/ball/settings"][()])["n_states"] == 6


def test_add_demonstration_validates_with_clear_messages(session):
    s = Session.new("wam")
    good = new_demo()
    bad_joint = dict(good, joints={"shoulder_of_nobody": good["t"] * 0})
    with pytest.raises(SessionError, match="names joint 'shoulder_of_nobody'.*j1"):
        s.add_demonstration(**bad_joint)
    poses = {"racket": good["poses"]["racket"] * np.array([1, 1, 1, 2, 2, 2, 2])}
    with pytest.raises(SessionError, match="'poses' 'racket' holds quaternions that are not unit"):
        s.add_demonstration(good["t"], poses, good["joints"])
    t = good["t"].copy()
    t[5] += 0.003
    with pytest.raises(SessionError, match="'t' is not uniformly sampled"):
        s.add_demonstration(t, good["poses"], good["joints"])
    with pytest.raises(SessionError, match="'t' does not increase"):
        s.add_demonstration(good["t"][::-1], good["poses"], good["joints"])
    nan = {"racket": good["poses"]["racket"].copy()}
    nan["racket"][3, 0] = np.nan
    with pytest.raises(SessionError, match="NaN or infinite"):
        s.add_demonstration(good["t"], nan, good["joints"])
    with pytest.raises(SessionError, match=r"shape \(80, 6\); expected \(80, 7\)"):
        s.add_demonstration(good["t"], {"racket": good["poses"]["racket"][:, :6]}, {})
    with pytest.raises(SessionError, match="unknown; choose one of"):
        Session.new("r2d2")
    assert s.demonstrations == []


def test_demonstration_edits_and_copies():
    s = Session.new("wam")
    args = new_demo()
    d0 = s.add_demonstration(**args)
    args["poses"]["racket"][:] = 0.0  # the session keeps its own copy
    assert np.abs(d0.poses["racket"][:, 3:]).sum() > 0
    d1 = s.add_demonstration(**new_demo(seed=1), name="B", source="drag")
    assert [d.name for d in s.demonstrations] == ["demo 1", "B"] and d1.source == "drag"
    s.set_enabled(0, False)
    assert s.enabled_demonstrations() == [d1]
    s.rename_demonstration(-1, "renamed")
    assert d1.name == "renamed"
    assert s.remove_demonstration(0) is d0 and s.demonstrations == [d1]
    with pytest.raises(SessionError, match="no demonstration 5; the session has 1"):
        s.remove_demonstration(5)
    with pytest.raises(SessionError, match="'source' is 'telepathy'"):
        s.add_demonstration(**new_demo(), source="telepathy")


def test_models_and_reproductions_are_validated(session):
    m = session.models["ball"]
    bad = ModelRecord(m.priors, m.trans * 2, m.means, m.covs, {})
    with pytest.raises(SessionError, match="model 'ball' 'trans' must be non-negative and sum to 1"):
        Session.new("wam").set_model("ball", bad)
    covs = m.covs.copy()
    covs[0] = -np.eye(covs.shape[1])
    with pytest.raises(SessionError, match="not positive definite"):
        Session.new("wam").set_model("ball", ModelRecord(m.priors, m.trans, m.means, covs))
    with pytest.raises(SessionError, match="settings' cannot be stored as JSON"):
        Session.new("wam").set_model("ball", ModelRecord(m.priors, m.trans, m.means, m.covs, {"f": object()}))
    stored = Session.new("wam").set_model("ball", ModelRecord.from_model(m, n_states=np.int64(6), bic={6: np.float64(-1.5)}))
    assert stored.settings == {"n_states": 6, "bic": {"6": -1.5}} and type(stored.settings["n_states"]) is int
    np.testing.assert_array_equal(stored.covs, m.covs)
    r = session.reproductions[0]
    with pytest.raises(SessionError, match="'start' has 2 values; 'x' has 3 columns"):
        Session.new("wam").add_reproduction(Reproduction("r", r.t, r.x, {}, np.zeros(2)))
    with pytest.raises(SessionError, match="names joint 'elbow9'"):
        Session.new("wam").add_reproduction(Reproduction("r", r.t, r.x, {"elbow9": r.t}))


def test_finals_are_a_dataset_and_files_with_finals_in_the_settings_migrate(tmp_path, session):
    from teach_app.session import seal_file

    frame, m = next(iter(session.models.items()))
    finals = np.arange(1.0, len(m.priors) + 1) / np.arange(1.0, len(m.priors) + 1).sum()
    s = Session.new("wam")
    s.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs, {"n_states": 6}, finals))
    with pytest.raises(SessionError, match=f"model {frame!r} 'finals' has shape"):
        s.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs, {}, finals[:-1]))
    path = save_session(s, tmp_path / "s.h5")
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f[f"models/{frame}/finals"][()], finals)
        assert json.loads(f[f"models/{frame}/settings"][()]) == {"n_states": 6}
    np.testing.assert_array_equal(load_session(path).models[frame].finals, finals)
    # A file of before: the finals in the settings JSON, no dataset.
    with h5py.File(path, "r+") as f:
        del f[f"models/{frame}/finals"], f[f"models/{frame}/settings"]
        f.create_dataset(f"models/{frame}/settings", data=json.dumps({"n_states": 6, "finals": finals.tolist()}),
                         dtype=h5py.string_dtype())
    seal_file(path)
    old = load_session(path).models[frame]
    np.testing.assert_array_equal(old.finals, finals)
    assert old.settings == {"n_states": 6}
    assert load_session(save_session(Session.new("wam"), tmp_path / "empty.h5")).models == {}
    s.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs))  # no finals: none stored
    assert load_session(save_session(s, tmp_path / "none.h5")).models[frame].finals is None


def test_demonstration_in_frame_matches_matrices(session):
    demo = session.demonstrations[2]
    rel = demonstration_in_frame(demo, "racket", "ball")
    expected = np.linalg.inv(pose_to_matrix(demo.landmarks["ball"])) @ pose_to_matrix(demo.poses["racket"])
    np.testing.assert_allclose(pose_to_matrix(rel), expected, atol=1e-12)
    np.testing.assert_allclose(rel[:, :3], matrix_to_pose(expected)[:, :3], atol=1e-12)
    assert (np.sum(rel[1:, 3:] * rel[:-1, 3:], axis=1) > 0).all()  # continuous hemisphere
    world = demonstration_in_frame(demo, "racket")
    np.testing.assert_allclose(pose_to_matrix(world), pose_to_matrix(demo.poses["racket"]), atol=1e-12)
    with pytest.raises(SessionError, match="no pose for landmark 'plate'"):
        demonstration_in_frame(demo, "racket", "plate")


def test_save_keeps_previous_version_as_bak(tmp_path, session):
    path = tmp_path / "s.h5"
    save_session(session, path)
    first = path.read_bytes()
    s2 = load_session(path)
    s2.notes = "second version"
    save_session(s2, path)
    assert backup_path(path).read_bytes() == first
    assert load_session(backup_path(path)).notes == session.notes
    assert load_session(path).notes == "second version"
    assert sorted(os.listdir(tmp_path)) == ["s.h5", "s.h5.bak"]


def test_invalid_session_is_not_written(tmp_path, session):
    path = save_session(session, tmp_path / "s.h5")
    before = path.read_bytes()
    broken = load_session(path)
    broken.demonstrations[0].poses["racket"][4, 3:] = [2.0, 0, 0, 0]
    with pytest.raises(SessionError, match="demonstration 0 'poses' 'racket' holds quaternions"):
        save_session(broken, path)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["s.h5"]


def test_autosave_appends_only_the_new_demonstration(tmp_path, session):
    path = tmp_path / "s.h5"
    s = synthetic_session("wam", n_demos=5, n_samples=80, seed=3)
    assert autosave(s, path) == "saved"  # first autosave of a new session is a full save
    size = path.stat().st_size
    assert autosave(s, path) == "unchanged" and not journal_dir(path).exists()
    s.add_demonstration(**new_demo(seed=7))
    assert s.dirty
    assert autosave(s, path) == "journal" and not s.dirty
    entry = journal_dir(path) / "000001.h5"
    assert path.stat().st_size == size  # the session file is not rewritten
    with h5py.File(entry, "r") as f:
        assert list(f["demos"]) == ["0000"] and f.attrs["kind"] == "journal"
        assert "models" not in f and "reproductions" not in f  # unchanged sections are skipped
    s.rename_demonstration(0, "first")
    s.set_enabled(1, False)
    s.remove_demonstration(2)
    s.notes = "edited"
    s.models.clear()
    assert autosave(s, path) == "journal"
    with h5py.File(journal_dir(path) / "000002.h5", "r") as f:
        assert list(f["demos"]) == [] and "models" in f and "reproductions" not in f

    loaded = load_session(path)
    assert session_differences(s, loaded) == []
    assert loaded.recovered_from_autosave and "recovered 2 autosave(s)" in loaded.recovered[0]
    loaded.add_demonstration(**new_demo(seed=8))
    assert autosave(loaded, path) == "journal" and (journal_dir(path) / "000003.h5").exists()
    again = load_session(path)
    assert session_differences(loaded, again) == []
    save_session(again, path)  # a full save folds the journal and removes it
    assert not journal_dir(path).exists()
    final = load_session(path)
    assert session_differences(loaded, final) == [] and not final.recovered_from_autosave


def test_stale_and_damaged_journal_entries(tmp_path, session):
    path = tmp_path / "s.h5"
    s = synthetic_session("wam", n_demos=2, n_samples=50, seed=4)
    save_session(s, path)
    for seed in (1, 2, 3):
        s.add_demonstration(**new_demo(seed=seed, n=50))
        autosave(s, path)
    # Damage entry 2: entry 1 is still recovered, the loss is reported, entry 3 is not applied.
    e2 = journal_dir(path) / "000002.h5"
    data = bytearray(e2.read_bytes())
    data[len(data) // 2] ^= 0xFF
    e2.write_bytes(bytes(data))
    loaded = load_session(path)
    assert len(loaded.demonstrations) == 3 and loaded.recovered_from_autosave
    assert any("000002.h5 could not be used" in m and "checksum" in m for m in loaded.recovered)
    # The next autosave continues after entry 1 and drops the cut-off history (entry 3).
    loaded.add_demonstration(**new_demo(seed=9, n=50))
    assert autosave(loaded, path) == "journal"
    assert sorted(os.listdir(journal_dir(path))) == ["000001.h5", "000002.h5"]
    again = load_session(path)
    assert session_differences(loaded, again) == [] and len(again.recovered) == 1
    # Entries left by a save that replaced the file but died before removing the journal.
    s3 = synthetic_session("wam", n_demos=2, n_samples=50, seed=4)
    save_session(s3, tmp_path / "other.h5")
    os.replace(tmp_path / "other.h5", path)
    stale = load_session(path)
    assert session_differences(s3, stale) == []
    assert any("removed 2 autosave entries already folded" in m for m in stale.recovered)
    assert not stale.recovered_from_autosave and os.listdir(journal_dir(path)) == []


def test_temporary_files_of_dead_writers_are_cleaned(tmp_path, session):
    path = save_session(session, tmp_path / "s.h5")
    dead_pid = 2**22 + 12345  # above the default pid_max: no such process
    leftover = tmp_path / f".s.h5.tmp-{dead_pid}-0badf00d"
    leftover.write_bytes(b"half a file")
    loaded = load_session(path)
    assert not leftover.exists() and any("interrupted save" in m for m in loaded.recovered)
    leftover.write_bytes(b"half a file")
    save_session(loaded, path)
    assert not leftover.exists()


def test_upload_size_is_checked_before_parsing(session):
    data = session_to_bytes(session)
    with pytest.raises(SessionError, match=r"upload limit is 0 MB"):
        session_from_bytes(data, max_bytes=len(data) - 1)
    with pytest.raises(SessionError, match="upload limit is 200 MB"):
        session_from_bytes(b"\0" * (200 * 2**20 + 1))  # would be "not a session" if parsed
    with pytest.raises(SessionError, match="not a teach_app session file"):
        session_from_bytes(b"hello")


def test_schema_1_files_are_migrated(tmp_path):
    ref = synthetic_session("wam", n_demos=2, n_samples=40, seed=5)
    path = tmp_path / "old.h5"

    def xyzw(p):
        return np.concatenate([p[..., :3], p[..., 4:7], p[..., 3:4]], axis=-1)

    with h5py.File(path, "w") as f:
        f.attrs.update(format="teach_app session", schema_version=1, robot="wam",
                       created=ref.created, notes=ref.notes,
                       landmarks=json.dumps({k: xyzw(v).tolist() for k, v in ref.landmarks.items()}))
        for i, d in enumerate(ref.demonstrations):
            g = f.create_group(f"demos/{i:04d}")
            g.attrs.update(name=d.name, source=d.source, enabled=d.enabled,
                           landmarks=json.dumps({k: xyzw(v).tolist() for k, v in d.landmarks.items()}))
            g["t"] = d.t
            for e, p in d.poses.items():
                g[f"poses/{e}"] = xyzw(p)
            for j, q in d.joints.items():
                g[f"joints/{j}"] = q
    loaded = load_session(path)
    assert len(loaded.demonstrations) == 2 and loaded.models == {} and loaded.notes == ref.notes
    for a, b in zip(ref.demonstrations, loaded.demonstrations):
        np.testing.assert_array_equal(a.poses["racket"], b.poses["racket"])
        assert list(a.joints) == list(b.joints) and a.name == b.name
    np.testing.assert_array_equal(loaded.landmarks["ball"], ref.landmarks["ball"])
    save_session(loaded, path)  # saved in the current schema
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == SCHEMA_VERSION


def test_newer_schema_says_upgrade(tmp_path, session):
    path = save_session(session, tmp_path / "s.h5")
    with h5py.File(path, "r+") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    from teach_app.session import seal_file
    seal_file(path)
    with pytest.raises(SessionError, match="newer teach_app.*upgrade"):
        load_session(path)
    with pytest.raises(SessionError, match="there is no session file"):
        load_session(tmp_path / "missing.h5")


def test_a_file_written_with_plain_h5py_from_the_documented_layout_loads(tmp_path):
    """Another tool can write a session: no seal needed (no user block), layout as in docs/session-format.md."""
    t = np.arange(30) * 0.02
    racket = np.zeros((30, 7))
    racket[:, 0] = np.linspace(0.3, 0.6, 30)
    racket[:, 3] = 1.0
    q = np.sin(t)
    path = tmp_path / "external.h5"
    with h5py.File(path, "w") as f:
        f.attrs.update(format="teach_app session", schema_version=2, kind="session", robot="wam",
                       created="2026-01-01T00:00:00+00:00", modified="2026-01-01T00:00:00+00:00",
                       app_version="other tool")
        f.create_dataset("notes", data="from a real robot", dtype=h5py.string_dtype())
        f.create_group("landmarks").attrs["names"] = "[]"
        f.create_group("models").attrs["frames"] = "[]"
        f.create_group("reproductions").attrs["count"] = 0
        demos = f.create_group("demos")
        demos.attrs["count"] = 1
        ds = demos.create_dataset("0000", data=np.column_stack([t, racket, q]))
        ds.attrs.update(columns=json.dumps(["t"] + [f"effector/racket/{c}" for c in
                                                    ("x", "y", "z", "qw", "qx", "qy", "qz")]
                                           + [f"joint/{WAM_JOINTS[1]}"]),
                        name="real", source="import", enabled=1, uid="0123456789abcdef" * 2,
                        landmark_names="[]", landmark_poses=np.zeros((0, 7)))
    s = load_session(path)
    assert s.notes == "from a real robot" and s.demonstrations[0].name == "real"
    np.testing.assert_array_equal(s.demonstrations[0].joints[WAM_JOINTS[1]], q)


def test_disk_errors_become_session_errors(tmp_path, session, monkeypatch):
    path = save_session(session, tmp_path / "s.h5")
    before = path.read_bytes()

    def disk_full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with monkeypatch.context() as m:  # the disk fills up while the new file is flushed
        m.setattr(os, "fsync", disk_full)
        with pytest.raises(SessionError, match="cannot write .*No space left.*previous file is unchanged"):
            save_session(session, path)
        s2 = load_session(path)
        s2.add_demonstration(**new_demo(seed=5))
        with pytest.raises(SessionError, match="cannot write .*No space left"):
            autosave(s2, path)
    assert path.read_bytes() == before and backup_path(path).read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["s.h5", "s.h5.bak", "s.h5.journal"]
    assert os.listdir(journal_dir(path)) == []  # the failed entry's temporary file is removed
    with pytest.raises(SessionError, match="folder .* does not exist"):
        save_session(session, tmp_path / "nowhere" / "s.h5")


def test_ends_are_a_dataset_checked_and_absent_in_older_files(tmp_path, session):
    frame, m = next(iter(session.models.items()))
    ends = np.asarray(m.means) + 0.01
    s = Session.new("wam")
    s.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs, {"n_states": 6}, m.finals, ends))
    with pytest.raises(SessionError, match=f"model {frame!r} ends has shape"):
        s.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs, {}, m.finals, ends[:-1]))
    with pytest.raises(SessionError, match="ends contains NaN"):
        s.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs, {}, m.finals, ends * np.nan))
    path = save_session(s, tmp_path / "s.h5")
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f[f"models/{frame}/ends"][()], ends)
    loaded = load_session(path).models[frame]
    np.testing.assert_array_equal(loaded.ends, ends)
    np.testing.assert_array_equal(loaded.hmm().ends, ends)   # the reproduction's goal comes back
    s.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs))   # a model of before: none stored
    assert load_session(save_session(s, tmp_path / "none.h5")).models[frame].ends is None
