"""Issue 16, headless: sessions are never overwritten by surprise, one scene per robot, opening a
session shows what was saved, and the page and ``teach-app fit`` learn with the same defaults."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.cli import main
from teach_app.model.selection import DEFAULT_CRITERION
from teach_app.robot.config import RigConfigError, _learning, load_rig_config
from teach_app.session import load_session
from teach_app.testing import HeadlessClient, running_app


def _reach(app, effector: str, offset, n: int = 15) -> None:
    """One recorded drag of ``effector`` from where it is by ``offset`` (m), scripted."""
    start = app.reached[effector][:3, 3]
    app.drag_effector(effector, start + np.linspace(0.0, 1.0, n)[:, None] * np.asarray(offset))


def _notified(client: HeadlessClient, text: str) -> bool:
    return any(text in n["body"] for n in client.notifications)


def _modal(client: HeadlessClient, title: str) -> bool:
    return any(g["type"] == "GuiModalMessage" and g["label"] == title for g in client.gui.values())


def _text(client: HeadlessClient, part: str) -> str:
    """The markdown holding ``part``, once it has arrived (a modal's text follows its title)."""
    holding = lambda c: any(part in str(g.get("_markdown", "")) for g in c.gui.values())
    client.wait_for(holding, 5.0)
    return next(str(g["_markdown"]) for g in client.gui.values() if part in str(g.get("_markdown", "")))


def _state(client: HeadlessClient) -> str:
    """The Session panel's line (robot, name, file, unsaved state)."""
    return next((str(g["_markdown"]) for g in client.gui.values() if " session **" in str(g.get("_markdown", ""))), "")


def test_a_save_never_replaces_another_session_without_asking(tmp_path):
    mine = tmp_path / "mine.h5"
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app, HeadlessClient(app.url) as c:
        _reach(app, "racket", [0.0, 0.12, 0.03])
        c.wait_for(lambda c: c.gui_value("Session name").startswith("wam-"), 10.0)  # its first autosave names it
        c.set("Session name", "mine")
        c.click("Save session")
        c.wait_for(lambda c: _notified(c, "Saved mine.h5"), 10.0)
        # Another robot: its own session, and the name box says so (not "mine").
        c.set("Robot", "hoap3")
        c.wait_for(lambda c: app.robot == "hoap3" and c.gui_value("Session name") == "", 20.0)
        _reach(app, "spoon", [0.0, 0.04, 0.03])
        c.wait_for(lambda c: c.gui_value("Session name").startswith("hoap3-"), 10.0)
        # Saving it as "mine" asks first: mine.h5 holds the WAM session.
        c.set("Session name", "mine")
        c.click("Save session")
        c.wait_for(lambda c: _modal(c, "Replace mine.h5?"), 10.0)
        question = _text(c, "holds another session:")
        assert "a wam session with 1 demonstration" in question
        assert load_session(mine).robot == "wam"
        c.click("Cancel")
        c.wait_for(lambda c: not _modal(c, "Replace mine.h5?"), 5.0)
        assert load_session(mine).robot == "wam"
        c.set("Session name", "spoon")
        c.click("Save session")
        c.wait_for(lambda c: _notified(c, "Saved spoon.h5"), 10.0)
        # Back to the WAM: its session and its name, as it was left.
        c.set("Robot", "wam")
        c.wait_for(lambda c: app.robot == "wam" and c.gui_value("Session name") == "mine", 20.0)
        assert len(app.session.demonstrations) == 1 and app.store.file_of(app.session) == mine
        # Opening a file shows its own name, whatever the box said before.
        c.wait_for(lambda c: "spoon" in c.find_gui("Saved sessions")["options"], 10.0)
        c.set("Saved sessions", "spoon")
        c.click("Open session")
        c.wait_for(lambda c: app.robot == "hoap3" and c.gui_value("Session name") == "spoon", 20.0)
        # A yes replaces it; the other session is kept in the backup.
        c.set("Session name", "mine")
        c.click("Save session")
        c.wait_for(lambda c: _modal(c, "Replace mine.h5?"), 10.0)
        c.click("Replace mine.h5")
        # (30 s: it once took longer than 10 s on a clean-clone run, under the suite's load.)
        c.wait_for(lambda c: _notified(c, "Saved mine.h5") and app.store.file_of(app.session) == mine, 30.0)
        assert load_session(mine).robot == "hoap3"
        assert load_session(tmp_path / "mine.h5.bak").robot == "wam"
        # The same session saved again, to its own file or to the one it came from, asks nothing.
        assert app.save_session() == mine and app.save_session("spoon") == tmp_path / "spoon.h5"


def test_an_example_opened_twice_is_two_sessions_and_an_upload_keeps_its_name(tmp_path):
    from teach_app.server.store import SaveConflict, SessionStore
    from teach_app.session import session_to_bytes

    store = SessionStore(tmp_path)
    first, second = store.initial("wam"), store.initial("wam")
    assert first.created != second.created and not first.dirty and store.name_of(first) == ""
    path = store.save(first, "strokes")
    with pytest.raises(SaveConflict) as raised:
        store.save(second, "strokes")  # the example again, with work of its own: another session
    assert raised.value.stored is not None and raised.value.stored.created == first.created
    assert store.save(load_session(path), "strokes") == path  # the same session: no question
    uploaded = store.from_bytes(session_to_bytes(first), "my strokes.h5")
    assert store.name_of(uploaded) == "my strokes"
    (tmp_path / "junk.h5").write_bytes(b"not a session")
    with pytest.raises(SaveConflict, match="not a readable session"):
        store.save(first, "junk")
    # An autosave never writes into a file that holds another session now: a new file.
    store._files[second] = path
    assert store.autosave(second) != path and load_session(path).created == first.created


def test_the_unsaved_state_is_one_truth(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app, HeadlessClient(app.url) as c:
        _reach(app, "racket", [0.0, 0.12, 0.03])
        assert app.modeling.wait(60.0)
        # The fit's models are stored and autosaved with the demonstration: nothing unsaved.
        c.wait_for(lambda c: "nothing unsaved" in _state(c) and "ball" in app.session.models, 10.0)
        assert not app.unsaved
        app.rename_demonstration(0, "kept")  # a rename is not autosaved
        c.wait_for(lambda c: "**unsaved changes**" in _state(c), 5.0)
        c.set("Robot", "hoap3")
        c.wait_for(lambda c: _modal(c, "Switch to hoap3?"), 10.0)
        question = _text(c, "has **unsaved changes**")
        assert "wam session" in question and app.robot == "wam" and app.unsaved
        c.click("Cancel")
        c.click("Save session")
        c.wait_for(lambda c: "nothing unsaved" in _state(c), 10.0)
        c.set("Robot", "hoap3")  # nothing unsaved: no question
        c.wait_for(lambda c: app.robot == "hoap3", 20.0)
        assert not _modal(c, "Switch to hoap3?")


def test_a_switch_leaves_nothing_of_the_previous_robot(tmp_path):
    with running_app(robot="wam", sessions_dir=tmp_path) as app, HeadlessClient(app.url) as c:
        assert app.modeling.wait(60.0)
        rep = app.reproducing
        i = rep.reproduce(play=True)  # still playing when the robot is switched
        c.wait_for(lambda c: f"/reproductions/{i}" in c.nodes and "/landmarks/ball/ball_stick" in c.nodes, 10.0)
        assert app.select_robot("hoap3", discard=True)
        c.wait_for(lambda c: "/gizmos/hoap3/spoon" in c.nodes and "/model/plate/gaussians" in c.nodes, 30.0)
        app.wait_idle()
        left = [n for n in c.nodes if "ball" in n or n.startswith(("/gizmos/wam", "/model/ball", "/props/pedestal"))]
        assert not left, left
        # The Playback panel and the scene show the HOAP-3 session's reproductions only.
        names = [r.name for r in app.session.reproductions]
        assert [item.name for item in rep.items] == names and rep.current is None
        assert {n for n in c.nodes if n.startswith("/reproductions/")} == {f"/reproductions/{k}" for k in range(len(names))}
        c.wait_for(lambda c: tuple(c.find_gui("Reproductions")["options"]) == (tuple(names) or ("-",)), 5.0)
        shown = c.find_gui("Reproductions")["value"]
        assert "Reproduction" not in str(shown) or shown in names
        # The WAM's player stopped: the robot shows HOAP-3's joints only, nothing failed.
        assert set(app.q) == set(app.rig.joint_names) and rep.error is None
        # And back: the WAM's scene again.
        assert app.select_robot("wam")
        c.wait_for(lambda c: {"/landmarks/ball/ball", "/landmarks/ball/ball_stand", "/gizmos/wam/racket"} <= set(c.nodes)
                   and "/gizmos/hoap3/spoon" not in c.nodes and "/landmarks/plate" not in c.nodes, 30.0)


def test_opening_a_session_shows_what_was_saved(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app, HeadlessClient(app.url) as c:
        m = app.modeling
        m.set_k(by_bic=False, n_states=3, orientation=False)
        for dy in (0.12, 0.10, 0.14):
            _reach(app, "racket", [0.0, dy, 0.03])
            _reach(app, "racket", [0.0, -dy, -0.03])
        assert m.wait(60.0) and m.results["ball"].n_states == 3
        app.save_session("three")
        app.save_session("bic")  # from now on its own file is bic.h5: what follows is autosaved there
        m.set_k(by_bic=True)
        assert m.wait(60.0) and m.by_bic
        by_bic = m.results["ball"].n_states
        assert by_bic != 3 and not app.unsaved
        # Another session with other settings in the panel.
        app.new_session()
        assert m.wait(10.0)
        c.set("Choose states by BIC", False)
        c.set("States", 5)
        c.wait_for(lambda c: not m.by_bic and m.n_states == 5, 5.0)
        for name, k, bic in (("three", 3, False), ("bic", by_bic, True)):
            job = m._job
            assert app.open_session(name)
            assert m.wait(30.0)
            # The stored model, its K and how it was chosen; nothing fitted again.
            assert m._job == job and m.results["ball"].n_states == k and m.by_bic is bic and not m.orientation
            c.wait_for(lambda c: c.gui_value("States") == k and c.gui_value("Choose states by BIC") is bic
                       and c.gui_value("Learn orientation") is False, 5.0)
            c.wait_for(lambda c: "nothing unsaved" in _state(c) and c.gui_value("Session name") == name, 5.0)
            assert not app.unsaved
        # A change of a setting refits.
        c.set("Choose states by BIC", False)
        c.set("States", 2)
        c.wait_for(lambda c: m._job > job and m.final and m.results["ball"].n_states == 2, 60.0)


@pytest.mark.parametrize("robot, effector, frame, p", [("wam", "racket", "ball", 6), ("hoap3", "spoon", "plate", 3)])
def test_teach_app_fit_without_flags_gives_the_pages_model(tmp_path, robot, effector, frame, p):
    defaults = load_rig_config(robot).learning
    assert defaults.orientation is (robot == "wam") and defaults.by_bic
    with running_app(robot=robot, new=True, sessions_dir=tmp_path) as app:
        for dy in (0.05, 0.04, 0.06):
            _reach(app, effector, [0.0, dy, 0.02])
            _reach(app, effector, [0.0, -dy, -0.02])
        assert app.modeling.wait(120.0)
        page = app.session.models[frame]
        path = app.save_session("page")
    assert main(["fit", str(path), "--out", str(tmp_path / "cli.h5")]) == 0
    cli = load_session(tmp_path / "cli.h5").models[frame]
    assert len(page.settings["pos_dims"]) == p and cli.settings["pos_dims"] == page.settings["pos_dims"]
    # HOAP-3's two landmarks of one effector: one task-parameterized HMM, K its default.
    expected = "tp-default" if robot == "hoap3" else DEFAULT_CRITERION
    assert cli.settings["chosen_by"] == page.settings["chosen_by"] == expected
    assert cli.means.shape == page.means.shape
    np.testing.assert_allclose(cli.means, page.means, atol=1e-6)
    np.testing.assert_allclose(cli.covs, page.covs, atol=1e-6)


def test_the_learning_defaults_are_checked():
    assert _learning({"orientation": True, "states": 4}, "x").n_states == 4
    for bad in ({"orientation": "yes"}, {"states": 0}, {"states": "many"}, {"k": 3}):
        with pytest.raises(RigConfigError, match=r"\[learning\]|learning\."):
            _learning(bad, "rig.toml")
