"""The task-parameterized HMM as the app stores, loads, checks and reproduces it (issue 14 item 4):
session files round trip, files of before it, hostile TP records, and the command line with
landmarks moved beyond the demonstrations."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from teach_app.cli import main
from teach_app.experiments.feeding_scene import Layout, random_layout
from teach_app.kinematics import load_rig
from teach_app.learning import reproduction
from teach_app.learning.fitting import fit_frames, fit_session
from teach_app.learning.landmark_models import tp_model
from teach_app.model import Reproducer, TaskFrame
from teach_app.model.tp_hmm import TPHMM
from teach_app.poses import matrix_to_pose, pose_to_matrix
from teach_app.resources import SHIPPED_SESSIONS_DIR
from teach_app.session import SessionError, load_session, save_session, seal_file, session_differences
from teach_app.session.fusion import fusion_of

FEEDING = SHIPPED_SESSIONS_DIR / "hoap3_feeding.h5"


@pytest.fixture(scope="module")
def demos_only(tmp_path_factory):
    """The shipped feeding demonstrations (two landmarks), without models."""
    session = load_session(FEEDING)
    session.models = {}
    session.reproductions = []
    return session


@pytest.fixture(scope="module")
def tp_file(demos_only, tmp_path_factory):
    session = load_session(FEEDING)
    session.models, session.reproductions = {}, []
    results = fit_session(session)
    assert all(r.ok for r in results.values())
    return save_session(session, tmp_path_factory.mktemp("tp") / "tp.h5"), results


def _start(session):
    return reproduction.default_start(session)


def test_default_fit_is_one_tp_hmm_stored_per_frame(tp_file):
    path, results = tp_file
    session = load_session(path)
    assert list(session.models) == ["plate", "mouth"]
    for frame, rec in session.models.items():
        assert fusion_of(rec) == "tp-hmm" and rec.settings["frames"] == ["plate", "mouth"]
        assert rec.settings["chosen_by"] == "tp-default" and rec.means.shape == (10, 6)
        assert rec.goal_mean.shape == (6,) and rec.goal_cov.shape == (6, 6)
    model = tp_model(results)
    assert isinstance(model, TPHMM) and model.frame_names == ("plate", "mouth")
    # Each frame's record is the model seen from that frame (its ellipsoids at its landmark).
    for j, frame in enumerate(model.frame_names):
        np.testing.assert_array_equal(session.models[frame].means, model.means[:, j])
        np.testing.assert_array_equal(session.models[frame].covs, model.covs[:, j])
        np.testing.assert_array_equal(session.models[frame].goal_cov, model.goal_covs[j])


def test_tp_session_round_trip_gives_identical_arrays_and_reproduction(tp_file, tmp_path):
    path, _ = tp_file
    session = load_session(path)
    again = load_session(save_session(session, tmp_path / "again.h5"))
    assert [d for d in session_differences(session, again) if not d.startswith(("created", "uid"))] == []
    rig = load_rig("hoap3")
    items = [reproduction.roll_out(reproduction.prepare(s, rig, _start(s)), rig) for s in (session, again)]
    assert items[0].controller == "lqr" and items[0].settings["fusion"] == "tp-hmm"
    np.testing.assert_array_equal(items[0].x, items[1].x)
    np.testing.assert_array_equal(items[0].q, items[1].q)
    # It reaches the mouth where the session has it, inside the region, and says nothing is wrong.
    mouth = pose_to_matrix(session.landmarks["mouth"]) if "mouth" in session.landmarks else \
        rig.landmarks["mouth"].pose
    assert np.linalg.norm(items[0].positions[-1] - mouth[:3, 3]) < 0.02
    assert items[0].problem is None and items[0].settings["stop_step"] is None


def test_a_per_frame_file_of_before_loads_and_reproduces_as_before(demos_only, tmp_path):
    session = load_session(FEEDING)
    session.models, session.reproductions = {}, []
    results = fit_frames(session, fusion="per-frame", n_states=5)
    for frame, r in results.items():
        record = r.record()
        assert record.settings.pop("fusion") == "per-frame"  # files of before it have no such key
        session.set_model(frame, record)
    old = load_session(save_session(session, tmp_path / "old.h5"))
    assert all(fusion_of(r) == "per-frame" and r.goal_mean is None for r in old.models.values())
    rig = load_rig("hoap3")
    item = reproduction.roll_out(reproduction.prepare(old, rig, _start(old)), rig)
    assert item.controller == "extended" and item.settings["fusion"] == "per-frame" and item.reproducer.fused is None
    # As the paper's fusion reproduces it: one Reproducer of the frames' HMMs, its defaults.
    poses = {f: reproduction.frame_matrix(old, rig, f) for f in old.models}
    direct = Reproducer({f: r.hmm() for f, r in old.models.items()}, pos_dims=[0, 1, 2], vel_dims=[3, 4, 5],
                        dt=old.models["plate"].settings["dt"],
                        frames={f: TaskFrame(m[:3, 3], m[:3, :3]) for f, m in poses.items()})
    np.testing.assert_array_equal(item.x, direct.rollout(item.x0, item.n - 1).x)


def _edited(path, tmp_path, edit) -> str:
    out = tmp_path / "edited.h5"
    out.write_bytes(path.read_bytes())
    with h5py.File(out, "r+") as f:
        edit(f["models"])
    seal_file(out)
    return out


@pytest.mark.parametrize("edit, words", [
    (lambda m: m["mouth"]["trans"].__setitem__((0, slice(None)), np.roll(m["mouth"]["trans"][0], 1)),
     ["'mouth'", "'trans'", "differs"]),
    (lambda m: (m["plate"].__delitem__("goal_cov"), m["plate"].create_dataset("goal_cov", data=np.eye(5))),
     ["'plate'", "goal_cov", "(6, 6)"]),
    (lambda m: m["mouth"]["goal_mean"].__setitem__(2, np.nan), ["'mouth'", "goal_mean", "NaN"]),
    (lambda m: m["plate"].__delitem__("goal_mean"), ["'plate'", "goal_cov", "goal_mean"]),
    (lambda m: (m.__delitem__("mouth"), m.attrs.__setitem__("frames", json.dumps(["plate"]))),
     ["'mouth'", "missing"]),
    (lambda m: m["mouth"]["means"].__setitem__((0, 0), np.inf), ["'mouth'", "means"]),
])
def test_hostile_tp_records_are_refused_naming_the_frame(tp_file, tmp_path, edit, words):
    path, _ = tp_file
    bad = _edited(path, tmp_path, edit)
    with pytest.raises(SessionError) as err:
        load_session(bad)
    assert all(w in str(err.value) for w in words), str(err.value)


def test_mismatched_frames_in_memory_are_a_clear_error(tp_file):
    _, results = tp_file
    first = dict(results)
    first["mouth"].learned.settings["frames"] = ["mouth", "plate"]
    try:
        with pytest.raises(ValueError, match="'plate'|'mouth'"):
            tp_model(first)
    finally:
        first["mouth"].learned.settings["frames"] = ["plate", "mouth"]


def _moved(path, tmp_path, layout: Layout, name: str):
    session = load_session(path)
    rig = load_rig("hoap3")
    poses = layout.poses(rig)
    for frame, pose in poses.items():
        session.set_landmark(frame, matrix_to_pose(pose))
    return save_session(session, tmp_path / name), poses


def test_fit_and_reproduce_with_the_landmarks_moved_twice_beyond_the_demonstrations(tmp_path, capsys):
    fitted = tmp_path / "fed.h5"
    assert main(["fit", str(FEEDING), "--out", str(fitted)]) == 0
    assert "(tp-default), one task-parameterized HMM over plate + mouth" in capsys.readouterr().out
    rng = np.random.default_rng(5)
    for i in range(3):
        moved, poses = _moved(fitted, tmp_path, random_layout(rng, 2.0), f"moved{i}.h5")
        out = tmp_path / f"out{i}.h5"
        code = main(["reproduce", str(moved), "--out", str(out)])
        printed = capsys.readouterr()
        if code == 0:  # it reached: the spoon ends in the moved mouth and passed the moved plate
            rep = load_session(out).reproductions[-1]
            assert rep.settings["controller"] == "lqr" and not rep.settings["failed"]
            assert np.linalg.norm(rep.x[-1, :3] - poses["mouth"][:3, 3]) < 0.02
            assert np.linalg.norm(rep.x[:, :3] - poses["plate"][:3, 3], axis=1).min() < 0.03
        else:  # or it says why in a sentence and writes nothing
            assert code == 2 and printed.err.strip().endswith("Nothing written.") and not out.exists()


def test_a_mouth_far_beyond_reach_stops_with_a_sentence_and_writes_nothing(tmp_path, capsys):
    fitted = tmp_path / "fed.h5"
    assert main(["fit", str(FEEDING), "--out", str(fitted)]) == 0
    moved, _ = _moved(fitted, tmp_path, Layout({"mouth": (0.6, 0.5, 1.0)}), "far.h5")
    out, csv = tmp_path / "out.h5", tmp_path / "joints.csv"
    capsys.readouterr()
    assert main(["reproduce", str(moved), "--out", str(out), "--csv", str(csv)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("teach-app reproduce: ") and "outside the region the demonstrations cover" in err
    assert err.count("\n") == 1 and not out.exists() and not csv.exists()


def test_frames_of_two_effectors_get_one_hmm_each_and_say_why(demos_only):
    from dataclasses import replace

    from teach_app.learning.training_data import training_data

    plate, mouth = training_data(demos_only)
    results = fit_frames([plate, replace(mouth, effector="l_hand")], n_states=3)
    assert all(r.ok and r.settings["fusion"] == "per-frame" and "frames" not in r.settings for r in results.values())
    assert any("not one task-parameterized model" in n and "different effectors" in n
               for n in results["plate"].settings["notes"])
    # With the same effector, demonstrations that lack a landmark are left out of the one model.
    short = replace(mouth, demos=mouth.demos[1:], names=mouth.names[1:])
    results = fit_frames([plate, short], n_states=3)
    assert {r.settings["fusion"] for r in results.values()} == {"tp-hmm"}
    assert results["plate"].settings["demonstrations"] == mouth.names[1:]
    assert any(mouth.names[0] in n and "left out" in n for n in results["plate"].settings["notes"])


def test_one_hmm_per_frame_says_when_it_misses_the_end_landmark(tmp_path):
    """The paper's fusion with the mouth moved 5 cm and turned half a turn: the frames' regressions disagree and
    the reproduction ends far from the mouth; it says so (a goal of its own it has none: the
    surest frame's end), inside the region the demonstrations cover."""
    session = load_session(FEEDING)
    session.models, session.reproductions = {}, []
    fit_session(session, fusion="per-frame", n_states=4)
    rig = load_rig("hoap3")
    poses = Layout({"mouth": (0.05, 0.0, 3.14)}).poses(rig)
    session.set_landmark("mouth", matrix_to_pose(poses["mouth"]))
    request = reproduction.prepare(session, rig, _start(session))
    assert request.region is not None and request.region.contains(request.start)
    item = reproduction.roll_out(request, rig)
    assert item.settings["fusion"] == "per-frame" and item.reproducer.fused is None
    assert item.goal[0] == "mouth" and np.linalg.norm(item.goal[1] - poses["mouth"][:3, 3]) < 0.02
    miss = np.linalg.norm(item.positions[-1] - item.goal[1])
    assert miss > 0.1 and np.all(request.region.contains(item.positions))
    assert item.settings["failed"] and f"ended {100 * miss:.1f} cm from" in item.problem
    assert "'mouth'" in item.problem
    # The same layout with the default TP-HMM reaches the turned mouth.
    session.models = {}
    fit_session(session)
    item = reproduction.roll_out(reproduction.prepare(session, rig, _start(session)), rig)
    assert np.linalg.norm(item.positions[-1] - poses["mouth"][:3, 3]) < 0.02 and item.problem is None


def test_k_of_a_tp_hmm_by_bic_when_asked_and_its_default_otherwise(demos_only):
    from teach_app.learning.landmark_models import TP_CANDIDATES

    results = fit_frames(demos_only, criterion="bic")
    r = results["mouth"]
    assert r.settings["fusion"] == "tp-hmm" and r.settings["chosen_by"] == "bic"
    assert sorted(r.bic) == list(TP_CANDIDATES) and r.n_states == min(r.bic, key=r.bic.get)
    assert results["plate"].bic == r.bic
    other = fit_frames(demos_only, criterion="heldout")["plate"]
    assert other.n_states == 10 and other.settings["chosen_by"] == "tp-default"
    assert any("'heldout' chooses K for one HMM per landmark frame" in n for n in other.settings["notes"])
