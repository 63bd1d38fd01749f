"""The paper's two experiments end to end (reduced size), the scripted teacher, the SVG
plots, and the shipped sessions (regenerated and compared bit for bit)."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from teach_app.resources import SHIPPED_SESSIONS_DIR
from teach_app.experiments import SHIPPED, run, write_shipped_session
from teach_app.charts import Panel, figure, state_graph
from teach_app.experiments.teacher import ScriptedTeacher
from teach_app.kinematics import load_rig
from teach_app.session import load_session, session_differences

SVG = "{http://www.w3.org/2000/svg}svg"


def _check_files(out, names):
    for name in names:
        root = ET.parse(out / name).getroot()
        assert root.tag == SVG, name
        assert len(list(root.iter())) > 20, f"{name} is nearly empty"
    html = ET.parse(out / "report.html").getroot()
    imgs = [e.get("src") for e in html.iter("{http://www.w3.org/1999/xhtml}img")]
    assert sorted(imgs) == sorted(names)


def _mean_std(entry, n=3):
    for key in ("position", "velocity"):
        assert len(entry[key]["mean"]) == n and len(entry[key]["std"]) == n
        assert np.all(np.isfinite(entry[key]["mean"])) and np.all(np.array(entry[key]["std"]) >= 0)


def test_strokes_quick_writes_results_table_and_figures(tmp_path, capsys):
    assert run("strokes", ["--quick", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "topspin" in printed and "drive" in printed and "velocity at impact" in printed
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["quick"] is True and r["demonstrations"] == 4
    assert sorted(r["demonstration_kinds"]) == ["drive", "drive", "topspin", "topspin"]
    assert isinstance(r["reproductions"], int) and r["reproductions"] == 4
    # Measured: 4 of 4 starts follow their region's stroke, the two chains share no edge.
    assert isinstance(r["correct_choices"], int) and r["correct_choices"] >= 3
    assert r["chains"]["separate"] is True and r["chains"]["max_cross_transition"] <= 0.1
    assert r["chains"]["edges_within_chains"] >= 2  # the chains are drawn (at 100 Hz too)
    assert len(r["chosen"]) == len(r["start_kinds"]) == 4
    assert r["correct_choices"] == sum(a == b for a, b in zip(r["chosen"], r["start_kinds"]))
    assert r["n_states"] in (4, 6, 8) and set(r["bic"]) <= {"4", "6", "8"}
    assert set(r["impact"]) == {"topspin", "drive"}
    for kind, entry in r["impact"].items():
        assert entry["demonstration"]["n"] == 2
        _mean_std(entry["demonstration"])
        _mean_std(entry["reproduction"])
        # The teacher aims at the ball: its strokes pass within a centimetre of the centre.
        assert np.linalg.norm(entry["demonstration"]["position"]["mean"]) < 0.01
        assert np.linalg.norm(entry["demonstration"]["velocity"]["mean"]) > 0.2
    # The two strokes differ where it matters: the topspin rises through the ball, the drive is flat.
    assert r["impact"]["topspin"]["demonstration"]["velocity"]["mean"][2] > 0.3
    assert abs(r["impact"]["drive"]["demonstration"]["velocity"]["mean"][2]) < 0.15
    assert {"default", "no start offset", "paper"} <= set(r["variants"])
    assert set(r["chains"]["states"]) == {"topspin", "drive"}
    _check_files(tmp_path, ["strokes_trajectories.svg", "strokes_state_graph.svg", "strokes_poles.svg",
                            "strokes_bic.svg", "strokes_forward_variable.svg"])


def test_feeding_quick_writes_distances_per_layout(tmp_path, capsys):
    assert run("feeding", ["--quick", "--out", str(tmp_path)]) == 0
    assert "plate at scoop" in capsys.readouterr().out
    r = json.loads((tmp_path / "results.json").read_text())
    assert isinstance(r["layouts"], int) and r["layouts"] == 3
    for key in ("plate_distances", "mouth_distances"):
        d = np.array(r[key])
        # Measured inside the demonstrated range: plate 2.5-3.9 mm, mouth 8.3-9.9 mm.
        assert d.shape == (3,) and np.all(np.isfinite(d)) and np.all(d >= 0) and np.all(d < r["target"])
    assert r["target"] == 0.02 and r["plate_within_target"] == r["mouth_within_target"] == 3
    assert set(r["n_states"]) == {"plate", "mouth"} and all(1 <= k <= 12 for k in r["n_states"].values())
    assert r["demonstrations"] == 4 and r["paper_states"]["n_states"] == 4
    # The teacher's own demonstrations reach both landmarks (what the reproductions are held to).
    assert max(r["demonstration_distances"]["plate_distances"]) < 0.01
    assert max(r["demonstration_distances"]["mouth_distances"]) < 0.01
    assert np.array(r["outside"]["2.0"]["mouth_distances"]).shape == (2,)
    assert r["plate_within_target"] == int((np.array(r["plate_distances"]) <= 0.02).sum())
    _check_files(tmp_path, ["feeding_fig6.svg", "feeding_reproductions.svg"])


def test_unknown_experiment_is_refused():
    assert run("juggling", []) == 2


def _close(a, b) -> bool:
    """JSON-like values equal, floats to a relative 1e-7."""
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-7, abs_tol=1e-9)
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_session_is_what_the_generator_makes(name, tmp_path):
    """Full size, as shipped: regenerated (in a child process, PYTHONHASHSEED=0), the same
    demonstrations and models.

    On one machine generation is bit-reproducible; across CPUs OpenBLAS picks other kernels,
    whose last bits differ and grow through the IK iterations and EM to about 1e-8 (measured
    on two machines). So arrays agree to 1e-6 in their units, and the settings' numbers to a
    relative 1e-7."""
    hint = f"regenerate it: teach-app experiment {name} --session sessions/{SHIPPED[name]}"
    shipped = load_session(SHIPPED_SESSIONS_DIR / SHIPPED[name])
    fresh = load_session(write_shipped_session(name, tmp_path / SHIPPED[name]))
    assert fresh.robot == shipped.robot and fresh.notes == shipped.notes
    assert len(fresh.demonstrations) == (8 if name == "strokes" else 4)
    differences = [d for d in session_differences(fresh, shipped, atol=1e-6)
                   # new per file; and the fit's settings hold its duration (compared below without it)
                   if not d.startswith(("created", "uid")) and " uid:" not in d and "settings differ" not in d]
    assert differences == [], f"{differences[:5]}: {hint}"
    for frame in fresh.models:
        def plain(settings):
            return {k: v for k, v in settings.items() if k != "seconds"}
        assert _close(plain(fresh.models[frame].settings), plain(shipped.models[frame].settings)), hint
    assert (SHIPPED_SESSIONS_DIR / SHIPPED[name]).stat().st_size < 3_000_000


def test_teacher_is_seeded_and_drags_at_the_browser_rate():
    rig = load_rig("wam")
    start = rig.fk(rig.ready_q)["racket"]

    def path(u):
        out = np.repeat(start[None], len(u), axis=0)
        out[:, 1, 3] += 0.2 * np.sin(0.5 * np.pi * u)
        return out

    recordings = []
    for seed in (3, 3, 4):
        teacher = ScriptedTeacher(rig, "racket", seed=seed)
        teacher.move_to(start)
        times = teacher.event_times(1.0)
        assert abs(np.diff(times).mean() - 0.05) < 0.006 and times[-1] == 1.0
        recordings.append(teacher.demonstrate(path, 1.0))
    a, b, c = (r.poses["racket"] for r in recordings)
    assert a.shape == b.shape and a.tobytes() == b.tobytes()  # same seed: the same demonstration
    assert a.shape != c.shape or not np.array_equal(a, c)      # another seed: another hand
    rec = recordings[0]
    assert np.allclose(np.diff(rec.t), 0.01)
    assert abs(rec.poses["racket"][-1, 1] - (start[1, 3] + 0.2)) < 0.01  # reached the end, tremor aside
    # What is recorded is what the robot reached: FK of the recorded joints gives the poses.
    q = {j: rec.joints[j][-1] for j in rig.joint_names}
    assert np.linalg.norm(rig.fk(q)["racket"][:3, 3] - rec.poses["racket"][-1, :3]) < 1e-3


def test_state_graph_draws_an_arrow_where_leaving_goes_with_probability_above_the_threshold():
    # 100 Hz-like: states stay long, so every a_ij is small; 1 -> 2 takes 0.95 of the leaving.
    trans = np.array([[0.97, 0.03, 0.0, 0.0], [0.0, 0.96, 0.038, 0.002], [0.0, 0.0, 0.98, 0.02],
                      [0.001, 0.0, 0.0, 0.999]])
    priors = np.array([0.6, 0.0, 0.4, 0.0])
    width, height, group = state_graph(priors, trans, ["a", "a", "b", "b"])
    root = ET.fromstring(figure([(width, height, group)], 1))
    edges = sorted((int(e.get("data-from")), int(e.get("data-to"))) for e in root.iter("{http://www.w3.org/2000/svg}line")
                   if e.get("class") == "transition")
    assert edges == [(0, 1), (1, 2), (2, 3), (3, 0)]  # not 1 -> 3 (0.05 of its leaving), no self-loops
    priors_drawn = [e for e in root.iter("{http://www.w3.org/2000/svg}line") if e.get("class") == "prior"
                    and e.get("marker-end")]
    assert len(priors_drawn) == 2
    assert len(list(root.iter("{http://www.w3.org/2000/svg}circle"))) == 4


def test_panel_maps_data_into_its_box():
    panel = Panel("t", "x", "y", width=300, height=200)
    panel.line([0, 1, 2], [0, 1, 4])
    root = ET.fromstring(figure([panel], 1))
    pts = [tuple(map(float, p.split(","))) for p in
           next(root.iter("{http://www.w3.org/2000/svg}polyline")).get("points").split()]
    xs, ys = zip(*pts)
    assert xs[0] < xs[1] < xs[2] and ys[0] > ys[1] > ys[2]  # y grows upwards
    assert min(xs) >= 58 and max(xs) <= 300 - 12 and min(ys) >= 28 and max(ys) <= 200 - 42
