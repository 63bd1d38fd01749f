"""``teach-app fit / reproduce / export`` on real session files, without a browser."""

from __future__ import annotations

import csv
import re
import hashlib
import subprocess
import sys

import numpy as np

from teach_app.resources import SHIPPED_SESSIONS_DIR
from teach_app.cli import main
from teach_app.kinematics import load_rig
from teach_app.poses import pose_to_matrix
from teach_app.session import ModelRecord, Session, load_session, read_demonstration_csv, save_session
from teach_app.learning.training_data import mean_start

FEEDING = SHIPPED_SESSIONS_DIR / "hoap3_feeding.h5"


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_fit_reproduce_export_round_trip(tmp_path, capsys):
    before = _digest(FEEDING)
    out = tmp_path / "fed.h5"
    # The paper's fusion (one HMM per frame) with its 4 states; the default TP-HMM below.
    assert main(["fit", str(FEEDING), "--fusion", "per-frame", "--states", "4", "--out", str(out)]) == 0
    assert "plate: K = 4" in capsys.readouterr().out
    session = load_session(out)
    assert {f: m.priors.shape for f, m in session.models.items()} == {"plate": (4,), "mouth": (4,)}

    joints_csv = tmp_path / "joints.csv"
    assert main(["reproduce", str(out), "--csv", str(joints_csv), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    # With K = 4 on the shipped demonstrations a few steps pass about 1 mm beyond the HOAP-3
    # arm's reach (steps 121-127: 1.06-1.19 mm from the target), so not quite all are within 1 mm.
    share = float(re.search(r"IK within 1 mm at ([0-9.]+)% of steps", printed).group(1))
    assert share >= 95.0, printed
    assert "came to rest at the learned end" in printed  # its length follows from that
    session = load_session(out)
    assert len(session.reproductions) == 1
    rep = session.reproductions[0]
    assert rep.settings["at_rest"] and rep.settings["max_steps"] > len(rep.t)
    # From the demonstrations' mean start (IK reaches it within 1 mm).
    assert np.linalg.norm(rep.x[0, :3] - mean_start(session, "spoon")) < 1e-3
    rig = load_rig("hoap3")
    rows = list(csv.reader(joints_csv.open()))
    assert rows[0] == ["time", *rig.joint_names] and len(rows) == len(rep.t) + 1
    q = np.array(rows[1:], dtype=float)
    np.testing.assert_allclose(q[:, 0], rep.t)
    # The robot's hand follows the reproduction, and the reproduction ends where the
    # demonstrations end relative to the mouth, carried to the mouth's pose in the session.
    fk = np.array([rig.fk(dict(zip(rig.joint_names, row)))["spoon"][:3, 3] for row in q[::25, 1:]])
    assert np.max(np.linalg.norm(fk - rep.x[::25, :3], axis=1)) < 2e-3
    ends = []
    for d in session.enabled_demonstrations():
        m = pose_to_matrix(d.landmarks["mouth"])
        ends.append(m[:3, :3].T @ (d.poses["spoon"][-1, :3] - m[:3, 3]))
    mouth = pose_to_matrix(session.landmarks["mouth"]) if "mouth" in session.landmarks else rig.landmarks["mouth"].pose
    expected = mouth[:3, :3] @ np.mean(ends, axis=0) + mouth[:3, 3]
    assert np.linalg.norm(rep.x[-1, :3] - expected) < 0.02

    folder = tmp_path / "export"
    assert main(["export", str(out), "--out", str(folder)]) == 0
    files = sorted(p.name for p in folder.iterdir())
    n = len(session.demonstrations)
    assert files == [f"demonstration_{i + 1:03d}.csv" for i in range(n)] + ["reproduction_001_joints.csv"]
    back = read_demonstration_csv(folder / "demonstration_001.csv", "hoap3")
    np.testing.assert_array_equal(back.t, session.demonstrations[0].t)
    np.testing.assert_array_equal(back.poses["spoon"], session.demonstrations[0].poses["spoon"])
    assert _digest(FEEDING) == before  # the shipped session is only read


def test_commands_say_what_is_wrong(tmp_path, capsys):
    assert main(["reproduce", str(tmp_path / "missing.h5")]) == 2
    printed = capsys.readouterr()
    assert "missing.h5" in printed.err and printed.out == ""
    empty = save_session(Session.new("wam"), tmp_path / "empty.h5")
    assert main(["reproduce", str(empty)]) == 2
    assert "teach-app fit" in capsys.readouterr().err
    assert main(["fit", str(empty)]) == 2
    printed = capsys.readouterr()
    assert "no model" in printed.err and "no model" not in printed.out
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not a session")
    assert main(["export", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "teach-app export:" in capsys.readouterr().err


def test_fit_removes_stale_models_and_says_when_nothing_is_saved(tmp_path, capsys):
    session = load_session(FEEDING)
    plate = session.models["plate"]
    # A model of a frame the demonstrations no longer have (e.g. fitted before landmarks were
    # recorded): reproduce would use it next to the new ones.
    # (A per-frame model: the shipped session's own are the frames of one TP-HMM.)
    settings = {k: v for k, v in plate.settings.items() if k not in ("fusion", "frames")}
    session.set_model("world", ModelRecord(plate.priors, plate.trans, plate.means, plate.covs, settings))
    stale = save_session(session, tmp_path / "stale.h5")
    assert main(["fit", str(stale), "--states", "4"]) == 0
    printed = capsys.readouterr().out
    assert "nothing saved" in printed and "--out" in printed and "saved " not in printed
    assert set(load_session(stale).models) == {"plate", "mouth", "world"}  # untouched without --out
    assert main(["fit", str(stale), "--states", "4", "--out", str(stale)]) == 0
    assert "nothing saved" not in capsys.readouterr().out
    assert set(load_session(stale).models) == {"plate", "mouth"}


def test_reproduce_refuses_models_without_the_fit_settings(tmp_path, capsys):
    session = load_session(FEEDING)
    for frame, m in list(session.models.items()):
        session.set_model(frame, ModelRecord(m.priors, m.trans, m.means, m.covs, {}))
    bare = save_session(session, tmp_path / "bare.h5")
    assert main(["reproduce", str(bare), "--out", str(bare)]) == 2
    err = capsys.readouterr().err
    assert "teach-app reproduce:" in err and "'plate'" in err and "effector" in err and "teach-app fit" in err
    assert "Traceback" not in err and load_session(bare).reproductions == []


def test_the_command_line_is_built_without_the_heavy_libraries():
    code = ("import sys; from teach_app.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('placo', 'pinocchio', 'scipy', 'teach_app.kinematics', 'teach_app.robot') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_fit_criteria_on_the_command_line_are_the_models():
    from teach_app.cli.commands import FIT_CRITERIA
    from teach_app.model.selection import CRITERIA, DEFAULT_CRITERION
    from teach_app.session import model_settings

    assert set(FIT_CRITERIA) == set(CRITERIA) == set(model_settings.CRITERIA) and FIT_CRITERIA[0] == DEFAULT_CRITERION
