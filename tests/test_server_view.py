"""Issue 16, headless: gizmos easy to grab (sizes apart, View panel, turning-only drags), the
Demonstrations list's colours, and a Model panel that says what it shows."""

from __future__ import annotations

import colorsys
import itertools
import re

import numpy as np
import pytest

from teach_app.poses import matrix_to_quat, quat_multiply
from teach_app.server.gizmo_layout import START_BUDGET, fit_sizes, place_start, start_candidates
from teach_app.server.scene.rig import scene_extent
from teach_app.charts import line_chart_svg, state_graph_svg
from teach_app.server.scene.lines import RED_MARGIN, demo_color
from teach_app.testing import HeadlessClient, running_app


def _gizmos(client: HeadlessClient) -> dict[str, dict]:
    return {n: p for n, p in client.nodes.items() if p["type"] == "TransformControlsMessage"}


def _notified(client: HeadlessClient, text: str) -> bool:
    return any(text in n["body"] for n in client.notifications)


@pytest.mark.parametrize("robot", ["wam", "hoap3"])
def test_the_shipped_scenes_gizmos_do_not_overlap(tmp_path, robot):
    with running_app(robot=robot, sessions_dir=tmp_path) as app, HeadlessClient(app.url) as client:
        names = {*(h.name for h in app.scene.effector_gizmos.values()),
                 *(h.name for h in app.scene.landmark_gizmos.values()), "/gizmos/start"}
        client.wait_for(lambda c: names <= set(_gizmos(c)), 10.0)
        app.wait_idle()
        gizmos = _gizmos(client)
        assert set(gizmos) == names
        for (a, pa), (b, pb) in itertools.combinations(gizmos.items(), 2):
            d = np.linalg.norm(np.asarray(pa["position"]) - np.asarray(pb["position"]))
            assert d > pa["scale"] + pb["scale"], f"{a} ({pa['scale']:.3f}) and {b} ({pb['scale']:.3f}) overlap: {d:.3f} m"
        # Large enough to grab on the screen, whose view frames the scene radius: HOAP-3's were 3 cm
        # (a tenth of its 0.3 m scene) with the start between the plate and the spoon.
        radius = scene_extent(app.rig)[1]
        assert all(p["scale"] >= 0.18 * radius for p in gizmos.values()), {n: p["scale"] for n, p in gizmos.items()}
        # The start point is where the demonstrations start, moved a little to make room.
        from teach_app.learning.training_data import frame_effector, mean_start, session_frames

        session = app.session
        mean = mean_start(session, frame_effector(session, session_frames(session)[0]))
        assert np.linalg.norm(app.reproducing.start - mean) <= START_BUDGET * radius + 1e-9


def test_sizes_and_the_start_point_keep_gizmos_apart():
    centres = {"a": np.zeros(3), "b": np.array([0.1, 0.0, 0.0]), "c": np.array([1.0, 0.0, 0.0])}
    sizes = fit_sizes(centres, {"a": 0.2, "b": 0.03, "c": 0.2})
    assert sizes == pytest.approx({"a": 0.045, "b": 0.03, "c": 0.2})
    # A start between two gizmos 0.2 m apart goes aside, as little as makes every size largest.
    others, pref = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]), np.array([0.1, 0.1])
    p = place_start(np.array([0.08, 0.0, 0.0]), others, pref, 0.06, 0.1)
    d = np.linalg.norm(others - p, axis=1)
    assert 0.045 * 2 < d.min() and np.linalg.norm(p - [0.08, 0.0, 0.0]) <= 0.1 + 1e-12
    assert abs(p[0] - 0.1) < 0.02 and np.linalg.norm(p[1:]) > 0.05  # aside, near the middle
    alone = np.array([0.5, 0.5, 0.5])  # far from both already: not moved
    assert np.array_equal(place_start(alone, others, pref, 0.06, 0.1), alone)
    ranked = start_candidates(np.array([0.08, 0.0, 0.0]), others, pref, 0.06, 0.1)
    assert np.array_equal(ranked[0], p) and len(ranked) == 2001  # the rest in order, for the reach test
    assert np.all(np.linalg.norm(ranked - [0.08, 0.0, 0.0], axis=1) <= 0.1 + 1e-12)


def test_view_panel_resets_the_camera_hides_and_sizes_the_gizmos(tmp_path):
    with running_app(robot="wam", sessions_dir=tmp_path) as app, HeadlessClient(app.url) as client:
        names = {"/gizmos/wam/racket", "/landmarks/ball", "/gizmos/start"}
        client.wait_for(lambda c: names <= set(_gizmos(c)), 10.0)
        before = {n: p["scale"] for n, p in _gizmos(client).items()}
        client.set("Gizmo size", 2.0)
        client.wait_for(lambda c: all(abs(p["scale"] - 2 * before[n]) < 1e-9 for n, p in _gizmos(c).items()), 5.0)
        client.set("Show gizmos", False)
        client.wait_for(lambda c: all(p["disable_axes"] and p["disable_sliders"] and p["disable_rotations"]
                                      for p in _gizmos(c).values()), 5.0)
        assert client.nodes["/landmarks/ball/ball"]["visible"]  # what hangs on a gizmo stays
        client.set("Show gizmos", True)
        client.wait_for(lambda c: not c.nodes["/gizmos/wam/racket"]["disable_rotations"]  # the racket turns
                        and c.nodes["/landmarks/ball"]["disable_rotations"]               # the ball does not
                        and not any(p["disable_axes"] for p in _gizmos(c).values()), 5.0)
        # Reset view: the camera looks at the robot again.
        looked: list[np.ndarray] = []
        apply = client._apply

        def spy(m: dict) -> None:
            if m.get("type") == "SetCameraLookAtMessage":
                looked.append(np.asarray(m["look_at"], dtype=float))
            apply(m)

        client._apply = spy
        from teach_app.server.scene import scene_extent

        client.click("Reset view")
        client.wait_for(lambda c: bool(looked), 5.0)
        assert np.allclose(looked[-1], scene_extent(app.rig)[0])
        # Shadows off: the lights are sent again, casting none.
        lights: list[dict] = []
        client._apply = lambda m: (lights.append(m) if m.get("type") == "EnableLightsMessage" else None, spy(m))
        client.set("Shadows", False)
        client.wait_for(lambda c: bool(lights) and lights[-1]["cast_shadow"] is False and lights[-1]["enabled"], 5.0)
        camera = next(iter(app.server.get_clients().values())).camera
        assert np.allclose(camera.look_at, scene_extent(app.rig)[0])


def test_a_drag_that_only_turns_the_hand_is_refused_unless_the_orientation_is_learned(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app, HeadlessClient(app.url) as client:
        client.set("Learn orientation", False)
        client.wait_for(lambda c: not app.modeling.orientation, 5.0)
        T = app.reached["racket"]
        q0 = matrix_to_quat(T[:3, :3])
        angles = np.linspace(0.0, 0.6, 21)  # a tilt about the world x axis: the face normal turns
        wxyz = quat_multiply(np.stack([np.cos(angles / 2), np.sin(angles / 2), 0 * angles, 0 * angles], 1), q0)
        still = np.repeat(T[None, :3, 3], len(angles), axis=0)
        client.drag("/gizmos/wam/racket", still, wxyz)
        client.wait_for(lambda c: _notified(c, "the hand turned but did not move"), 10.0)
        assert not app.session.demonstrations
        client.set("Learn orientation", True)
        client.wait_for(lambda c: app.modeling.orientation, 5.0)
        client.drag("/gizmos/wam/racket", still, wxyz[::-1])
        client.wait_for(lambda c: len(app.session.demonstrations) == 1, 10.0)


def test_replay_colours_are_never_red():
    for i in range(200):
        r, g, b = demo_color(i)
        hue = colorsys.rgb_to_hsv(r / 255, g / 255, b / 255)[0]
        assert RED_MARGIN - 0.01 <= hue <= 1 - RED_MARGIN + 0.01, (i, hue)
    assert len({demo_color(i) for i in range(12)}) == 12


def _texts(svg: str) -> list[tuple[float, float, str]]:
    return [(float(x), float(y), t) for x, y, t in re.findall(r'<text[^>]* x="([-\d.]+)" y="([-\d.]+)"[^>]*>([^<]*)<', svg)]


def test_the_state_graph_keeps_its_labels_inside():
    rng = np.random.default_rng(0)
    for k in range(1, 13):
        priors = rng.dirichlet(np.ones(k)) * 0.7 + 0.02  # every prior drawn (>= 0.01)
        trans = rng.dirichlet(np.ones(k), size=k)
        svg = state_graph_svg(priors, trans, title="states in frame ball")
        labels = [(x, y, t) for x, y, t in _texts(svg) if re.fullmatch(r"π=\d\.\d\d", t)]
        assert len(labels) == k
        for x, y, t in labels:  # a label of 6 characters at 10 px: about 17 px either side
            assert 17.0 <= x <= 243.0, (k, x, y, t)
            assert 11.0 <= x <= 249.0 and 9.0 <= y <= 258.0, (k, x, y, t)


def test_the_bic_chart_marks_every_missing_candidate():
    svg = line_chart_svg([1, 2, 3], [3.0, 1.0, 2.0], title="BIC", xlabel="K", mark=2,
                         missing={4: "the fit failed: degenerate", 5: "not fitted"})
    assert 'data-missing="2"' in svg and svg.count('class="missing"') == 2 and "degenerate" in svg
    digits = [(y, t) for _, y, t in _texts(svg) if t.isdigit()]
    axis = max(y for y, _ in digits)  # the x axis's ticks are the lowest texts
    assert [t for y, t in digits if y == axis] == ["1", "2", "3", "4", "5"]  # the axis has room for them


def _html(client: HeadlessClient, css_class: str) -> str:
    for element in client.gui.values():
        if element.get("type") == "GuiHtmlMessage" and f'class="{css_class}"' in element.get("content", ""):
            return element["content"]
    return ""


def test_the_model_panel_says_why_a_candidate_is_missing_and_shows_the_k_in_use(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app, HeadlessClient(app.url) as client:
        m = app.modeling
        m.criterion = "bic"  # every candidate searched (the default criterion stops at the first that reproduces)
        m.set_k(orientation=False)
        m.hmm_options = {"reg": 0.0}  # no regularisation: large K degenerate on one short reach
        start = app.reached["racket"][:3, 3]
        u = np.linspace(0.0, 1.0, 8)[:, None]  # 0.35 s: a few dozen samples
        app.drag_effector("racket", start + np.hstack([0.03 * np.sin(3 * u), 0.08 * u, 0.05 * np.sin(2 * np.pi * u)]),
                          realtime=True)
        assert m.wait(60.0)
        r = m.results["ball"]
        failed = sorted(int(k) for k in r.settings["failed"])
        assert failed and r.ok and set(r.bic) | set(failed) == set(range(1, 13))
        client.wait_for(lambda c: f'data-missing="{len(failed)}"' in _html(c, "chart"), 10.0)
        chart = _html(client, "chart")
        assert f"K = {r.n_states} in use, by BIC" in chart and "positive definite" in chart
        assert all(f'data-x="{k}"' in chart for k in failed)
        client.wait_for(lambda c: c.gui_value("States") == r.n_states and c.find_gui("States")["disabled"], 5.0)
