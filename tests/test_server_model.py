"""Auto-fit and the model view of the teaching server (WAM, headless client, real learner)."""

from __future__ import annotations

import os
import re
import signal

import numpy as np
import pytest

from teach_app.model.analysis import exit_probabilities
from teach_app.poses import matrix_to_quat, quat_multiply
from teach_app.session import load_session
from teach_app.testing import HeadlessClient, running_app

GAUSSIANS = "/model/ball/gaussians"


def demo_path(p0: np.ndarray, i: int, n: int = 21) -> np.ndarray:
    """A 1 s reach (n gizmo updates) from near ``p0`` to ``p0 + (5, 25, 5) cm`` with an arc up."""
    u = np.linspace(0.0, 1.0, n)[:, None]
    s = 3 * u**2 - 2 * u**3  # starts and ends at rest, as a hand does
    start = p0 + np.array([0.0, 0.02 * (i - 1.5), 0.015 * (i % 2)])
    end = p0 + np.array([0.05, 0.25, 0.05])
    return start + (end - start) * s + np.sin(np.pi * s) * [0.0, 0.0, 0.08 + 0.01 * i]


def teach(app, n_demos: int = 4, turn: float = 0.0) -> None:
    """Record ``n_demos`` demonstrations with real-time scripted drags of the racket gizmo
    (the hand is first brought to each start with recording off, as a person would); the
    racket turns by ``turn`` rad about the vertical during each."""
    p0 = app.reached["racket"][:3, 3].copy()
    q0 = matrix_to_quat(app.reached["racket"][:3, :3])
    for i in range(n_demos):
        path = demo_path(p0, i)
        angles = np.linspace(0.0, turn, len(path))
        wxyz = quat_multiply(np.stack([np.cos(angles / 2), 0 * angles, 0 * angles, np.sin(angles / 2)], 1), q0)
        app.set_record_drags(False)
        app.drag_effector("racket", np.linspace(app.reached["racket"][:3, 3], path[0], 4), wxyz[0], realtime=True)
        app.set_record_drags(True)
        app.drag_effector("racket", path, wxyz, realtime=True)
    assert len(app.session.demonstrations) == n_demos


def _html(client: HeadlessClient, css_class: str) -> str:
    for element in client.gui.values():
        if element.get("type") == "GuiHtmlMessage" and f'class="{css_class}"' in element.get("content", ""):
            return element["content"]
    return ""


def _n_instances(client: HeadlessClient) -> int:
    node = client.nodes.get(GAUSSIANS)
    return -1 if node is None else node["batched_positions"].size // 3


@pytest.fixture(scope="module")
def taught(tmp_path_factory):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path_factory.mktemp("model")) as app:
        teach(app)
        yield app


def test_the_model_appears_without_a_click(taught):
    app = taught
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: GAUSSIANS in c.nodes and app.modeling.final, 30.0)
        result = app.modeling.results["ball"]
        k = result.n_states
        assert result.ok and result.settings["chosen_by"] == "reproduction" and 2 <= k <= 12
        assert result.settings["demonstrations"] == [d.name for d in app.session.demonstrations]
        client.wait_for(lambda c: _n_instances(c) == k, 5.0)
        node = client.nodes[GAUSSIANS]
        assert node["batched_scales"].size == 3 * k and node["batched_colors"].size == 3 * k
        # Drawn in the ball's frame: the parent frame sits at the landmark.
        ball = app.landmark_poses()["ball"]
        assert np.allclose(client.nodes["/model/ball"]["position"], ball[:3], atol=1e-6)
        centres = node["batched_positions"].reshape(k, 3)
        assert np.allclose(centres, result.means[:, :3], atol=1e-5)
        # The state graph shows K states; the BIC curve has every candidate.
        client.wait_for(lambda c: _html(c, "poles").count("<tr>") == k + 1, 5.0)
        graph = _html(client, "state-graph")
        assert len(re.findall(r'<circle class="state', graph)) == k
        assert f'data-states="{k}"' in graph
        drawn = sorted((int(i), int(j)) for i, j in re.findall(r'class="transition" data-from="(\d+)" data-to="(\d+)"',
                                                              graph))
        exits = exit_probabilities(result.trans)  # a_ij / (1 - a_ii), zero on the diagonal
        assert drawn == [(i, j) for i in range(k) for j in range(k) if i != j and exits[i, j] > 0.1]
        assert k == 1 or drawn  # the chain is drawn, not only self-loops
        # The curve is the criterion's: every K scored, up to the one chosen (the search stops there).
        client.wait_for(lambda c: f'data-points="{len(result.bic)}"' in _html(c, "chart"), 5.0)
        assert max(result.bic) >= k
        assert "reproduction error" in _html(client, "chart")
        assert _html(client, "poles").count("<tr>") == k + 1
    # Stored in the session, so it is saved with it.
    assert app.session.models["ball"].priors.shape == (k,)
    path = app.save_session("taught")
    assert load_session(path).models["ball"].means.shape == result.means.shape


def test_with_bic_off_the_slider_k_is_used(taught):
    app = taught
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: GAUSSIANS in c.nodes and app.modeling.final, 30.0)
        client.set("Choose states by BIC", False)
        client.set("States", 3)
        client.wait_for(lambda c: _n_instances(c) == 3 and app.modeling.final, 30.0)
        result = app.modeling.results["ball"]
        assert result.n_states == 3 and result.settings["chosen_by"] == "fixed"
        client.wait_for(lambda c: len(re.findall(r'<circle class="state', _html(c, "state-graph"))) == 3, 5.0)
        assert app.session.models["ball"].priors.shape == (3,)
        # "Fit model" refits (a new job) and gives the same K.
        job = app.modeling._job
        client.click("Fit model")
        client.wait_for(lambda c: app.modeling._job > job and app.modeling.final, 30.0)
        assert app.modeling.results["ball"].n_states == 3
        client.set("Choose states by BIC", True)
        client.wait_for(lambda c: app.modeling.final
                        and app.modeling.results["ball"].settings["chosen_by"] == "reproduction", 30.0)


def test_the_ellipsoids_follow_their_landmark_while_it_is_dragged(taught):
    app = taught
    name = "/landmarks/ball"
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: GAUSSIANS in c.nodes and name in c.nodes and app.modeling.final, 30.0)
        start = app.landmark_poses()["ball"][:3].copy()
        owner = client.nodes[name].get("owner", "")
        wxyz = tuple(map(float, client.nodes[name]["wxyz"]))
        client.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": owner})
        try:
            for step in (0.02, 0.04):
                p = tuple(map(float, start + [0.0, step, 0.0]))
                client.send({"type": "TransformControlsUpdateMessage", "name": name, "wxyz": wxyz,
                             "position": p, "owner": owner})
                # Mid-drag (no drag end yet), the model's frame is already there.
                client.wait_for(lambda c: np.allclose(c.nodes["/model/ball"]["position"], p, atol=1e-6), 1.5)
        finally:
            client.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": owner})
        # The tab's drag has ended on the server before the scripted one starts (else it is refused).
        client.wait_for(lambda c: app.demonstrating.drag is None and app.wait_idle(1.0), 5.0)
    app.move_landmark("ball", start)
    assert np.allclose(app.landmark_poses()["ball"][:3], start)


def test_a_saved_model_is_shown_when_the_session_opens(taught, tmp_path):
    app = taught
    app.modeling.wait(30.0)
    k = app.modeling.results["ball"].n_states
    path = app.save_session("reopen")
    job = app.modeling._job
    assert app.open_session(path)
    assert app.modeling.wait(10.0)
    # Same demonstrations, same settings: the stored model is shown, nothing is refitted.
    assert app.modeling._job == job and app.modeling.results["ball"].n_states == k


def _panel_says(client: HeadlessClient, text: str) -> bool:
    return any(text in str(e.get("_markdown", "")) for e in client.gui.values())


def test_failures_are_shown_in_the_panel_and_learning_recovers(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app:
        with HeadlessClient(app.url) as client:
            p0 = app.reached["racket"][:3, 3]
            app.drag_effector("racket", p0 + np.linspace(0, 1, 11)[:, None] * [0.0, 0.1, 0.05], realtime=True)
            client.wait_for(lambda c: GAUSSIANS in c.nodes and app.modeling.final, 30.0)
            # The worker process dies (killed, out of memory) during a long fit: the fit says so,
            # the app lives on.
            app.modeling.hmm_options = {"tol": 0.0, "max_iter": 100_000}
            pid = app.modeling._learner.ping()
            client.click("Fit model")
            client.wait_for(lambda c: (app.modeling.progress or {}).get("iteration", 0) > 1, 30.0)
            os.kill(pid, signal.SIGKILL)
            client.wait_for(lambda c: app.modeling.final and not app.modeling.results["ball"].ok, 30.0)
            assert "learning process stopped" in app.modeling.results["ball"].error
            client.wait_for(lambda c: _panel_says(c, "learning process stopped") and GAUSSIANS not in c.nodes, 5.0)
            assert "ball" not in app.session.models
            app.modeling.hmm_options = {}
            client.click("Fit model")  # a fresh worker
            client.wait_for(lambda c: app.modeling.final and app.modeling.results["ball"].ok, 30.0)
            assert app.modeling._learner.ping() != pid
            client.wait_for(lambda c: GAUSSIANS in c.nodes, 5.0)
            # Nothing enabled: no model, and the panel says what to do.
            app.set_demonstration_enabled(0, False)
            client.wait_for(lambda c: GAUSSIANS not in c.nodes and _panel_says(c, "record demonstrations"), 10.0)
