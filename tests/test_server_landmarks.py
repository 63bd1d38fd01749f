"""The page with a task-parameterized HMM (HOAP-3 feeding, two landmarks, headless client): the
model forms by itself, each frame's ellipsoids ride on their landmark, the state graph and the
pole table are the fused model's, and a reproduction with a moved landmark reaches it."""

from __future__ import annotations

import re

import numpy as np
import pytest

from teach_app.poses import quat_multiply
from teach_app.resources import SHIPPED_SESSIONS_DIR
from teach_app.session import load_session, save_session
from teach_app.testing import HeadlessClient, running_app


def _html(client: HeadlessClient, css_class: str) -> str:
    for element in client.gui.values():
        if element.get("type") == "GuiHtmlMessage" and f'class="{css_class}"' in element.get("content", ""):
            return element["content"]
    return ""


def _instances(client: HeadlessClient, frame: str) -> int:
    node = client.nodes.get(f"/model/{frame}/gaussians")
    return -1 if node is None else node["batched_positions"].size // 3


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    folder = tmp_path_factory.mktemp("landmarks")
    session = load_session(SHIPPED_SESSIONS_DIR / "hoap3_feeding.h5")
    session.models, session.reproductions = {}, []  # the demonstrations only: the page learns them
    path = save_session(session, folder / "feeding.h5")
    with running_app(robot="hoap3", new=True, sessions_dir=folder) as server:
        assert server.open_session(path)
        yield server


def _mouth_end(app, mouth: np.ndarray) -> np.ndarray:
    """Where the demonstrations end relative to the mouth, carried to the mouth's pose ``(4, 4)``."""
    from teach_app.poses import pose_to_matrix

    ends = []
    for d in app.session.enabled_demonstrations():
        m = pose_to_matrix(d.landmarks["mouth"])
        ends.append(m[:3, :3].T @ (d.poses["spoon"][-1, :3] - m[:3, 3]))
    return mouth[:3, :3] @ np.mean(ends, axis=0) + mouth[:3, 3]


def test_tp_model_forms_follows_the_landmarks_and_reproduces_to_the_moved_mouth(app):
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: app.modeling.final and _instances(c, "plate") == 10
                        and _instances(c, "mouth") == 10, 60.0)
        results = app.modeling.results
        assert app.modeling.fusion == "tp-hmm"
        assert all(r.settings["fusion"] == "tp-hmm" and r.settings["chosen_by"] == "tp-default" for r in results.values())
        # Each frame's ellipsoids are that frame's view of the shared states, at its landmark.
        centres = client.nodes["/model/mouth/gaussians"]["batched_positions"].reshape(10, 3)
        assert np.allclose(centres, results["mouth"].means[:, :3], atol=1e-5)
        # No curve over K (K is the task-parameterized default), the shared chain, the fused poles.
        client.wait_for(lambda c: "task-parameterized default" in _html(c, "missing-k"), 5.0)
        graph = _html(client, "state-graph")
        assert len(re.findall(r'<circle class="state', graph)) == 10 and "task-parameterized" in graph
        client.wait_for(lambda c: _html(c, "poles").count("<tr>") == 11, 5.0)
        poles_before = _html(client, "poles")

        # Drag the mouth 4 cm sideways and 3 cm away and turn it by 0.25 rad (beyond the
        # demonstrations' +/- 3 cm and -0.15..0.2 rad): the mouth's ellipsoids ride along.
        mouth = client.nodes["/landmarks/mouth"]["position"]
        moved = mouth + np.array([0.03, 0.04, 0.0])
        turn = np.array([np.cos(0.125), 0.0, 0.0, np.sin(0.125)])
        wxyz = quat_multiply(turn, np.asarray(client.nodes["/landmarks/mouth"]["wxyz"], dtype=float))
        client.drag("/landmarks/mouth", np.linspace(mouth, moved, 6), wxyz)
        client.wait_for(lambda c: np.allclose(c.nodes["/model/mouth"]["position"], moved, atol=1e-6), 5.0)
        assert np.allclose(client.nodes["/model/plate"]["position"], app.landmark_matrix("plate")[:3, 3], atol=1e-6)
        assert abs(float(np.dot(client.nodes["/model/mouth"]["wxyz"], wxyz))) > 1 - 1e-9  # q and -q: one turn
        # The pole table is the states fused for the new layout (turned: the fused covariances change).
        client.wait_for(lambda c: _html(c, "poles") not in ("", poles_before), 5.0)

        client.click("Reproduce")
        client.wait_for(lambda c: "/reproductions/0" in c.nodes, 20.0)
        item = app.reproducing.items[0]
        assert item.controller == "lqr" and item.settings["fusion"] == "tp-hmm"
        pose = app.landmark_matrix("mouth")
        assert np.allclose(pose[:3, 3], moved, atol=1e-9)
        assert np.linalg.norm(item.positions[-1] - pose[:3, 3]) < 0.02
        assert np.linalg.norm(item.positions[-1] - _mouth_end(app, pose)) < 0.02
        assert item.problem is None and float(np.max(item.ik_error)) < 0.01
        assert app.reproducing.wait_played(30.0)
        # The Playback panel says it played and raises no "did not reach" (markdown escapes the brackets).
        client.wait_for(lambda c: any(r"Reproduction 1 \(lqr\)" in str(e.get("_markdown", "")) and "IK error" in
                                      str(e.get("_markdown", "")) for e in c.gui.values()), 5.0)
        assert not any("Did not reach" in str(e.get("_markdown", "")) for e in client.gui.values())


def test_the_fusion_dropdown_switches_to_one_hmm_per_frame_and_back(app):
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: app.modeling.final, 60.0)
        client.set("Landmark frames", "per-frame")
        client.wait_for(lambda c: app.modeling.final and app.modeling.fusion == "per-frame"
                        and all(r.settings.get("fusion") == "per-frame" for r in app.modeling.results.values()), 60.0)
        assert all("frames" not in r.settings for r in app.session.models.values())
        client.set("Landmark frames", "tp-hmm")
        client.wait_for(lambda c: app.modeling.final
                        and all(r.settings.get("fusion") == "tp-hmm" for r in app.modeling.results.values()), 60.0)
        assert {r.settings["frames"] == ["plate", "mouth"] for r in app.session.models.values()} == {True}


def test_a_mouth_moved_out_of_the_region_stops_and_the_panel_says_why(app):
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: app.modeling.final and app.modeling.fusion == "tp-hmm"
                        and all(r.settings.get("fusion") == "tp-hmm" for r in app.modeling.results.values()), 60.0)
        mouth = client.nodes["/landmarks/mouth"]["position"]
        far = mouth + np.array([0.0, 0.6, 0.3])  # 67 cm away: beyond every demonstration and the arm
        client.drag("/landmarks/mouth", np.linspace(mouth, far, 6))
        client.wait_for(lambda c: np.allclose(app.landmark_matrix("mouth")[:3, 3], far, atol=1e-9), 5.0)
        n = len(app.reproducing.items)
        client.click("Reproduce")
        client.wait_for(lambda c: f"/reproductions/{n}" in c.nodes, 20.0)
        item = app.reproducing.items[n]
        assert item.settings["failed"] and item.settings["stop_step"] == 0  # the hand does not move
        assert np.ptp(item.positions, axis=0).max() < 1e-9
        client.wait_for(lambda c: any("Did not reach its end" in str(e.get("_markdown", "")) and "outside the region"
                                      in str(e.get("_markdown", "")) for e in c.gui.values()), 10.0)
        assert "outside the region" in app.session.reproductions[-1].settings["message"]
