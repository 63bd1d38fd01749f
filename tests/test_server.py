"""The teaching server with the WAM, driven headless through viser's websocket protocol."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from teach_app.resources import SHIPPED_SESSIONS_DIR
from teach_app.kinematics import load_rig
from teach_app.poses import matrix_to_pose
from teach_app.session import load_session, session_to_bytes
from teach_app.testing import HeadlessClient, running_app, served_url

GIZMO = "/gizmos/wam/racket"


@pytest.fixture()
def app(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as server:
        yield server


def _path(client: HeadlessClient, name: str, offset, n: int = 21) -> np.ndarray:
    """``n`` positions from the gizmo's current position to ``+ offset`` (n=21: 1 s of drag)."""
    start = client.nodes[name]["position"]
    return start + np.linspace(0.0, 1.0, n)[:, None] * np.asarray(offset)


def _notified(client: HeadlessClient, text: str) -> bool:
    return any(text in n["body"] for n in client.notifications)


def test_drag_moves_the_robot_and_records_a_uniform_demonstration(app):
    with HeadlessClient(app.url) as client:
        nodes = client.nodes
        links = [n for n, p in nodes.items() if n.startswith("/robot/") and p["type"] == "FrameMessage"]
        shapes = [n for n, p in nodes.items() if n.startswith("/robot/") and p["type"] in ("MeshMessage", "GlbMessage")]
        assert len(links) >= 8 and len(shapes) >= 8  # the WAM's joint frames and its geometry
        assert nodes[GIZMO]["type"] == "TransformControlsMessage"
        assert "/landmarks/ball" in nodes and "/ground" in nodes
        before = {n: client.world_transform(n) for n in links}
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.15, 0.10]))
        client.wait_for(lambda c: "/demos/0" in c.nodes and _notified(c, "Recorded"), 10.0)
        moved = [n for n in links if not np.allclose(before[n], client.world_transform(n), atol=1e-6)]
        assert len(moved) >= 5
        # What the browser draws is the robot at the reached joint angles.
        racket = [n for n in links if n.endswith("/racket")][0]
        assert np.allclose(client.world_transform(racket), app.rig.fk(app.q)["racket"], atol=1e-6)

        assert len(app.session.demonstrations) == 1
        demo = app.session.demonstrations[0]
        assert 120 <= demo.n_samples <= 140  # 1 s of drag, then 0.3 s at rest where it was released
        assert np.allclose(np.diff(demo.t), 0.01, atol=1e-9)
        rig = load_rig("wam")
        fk = np.array([matrix_to_pose(rig.fk({j: demo.joints[j][k] for j in rig.joint_names})["racket"])
                       for k in range(demo.n_samples)])
        assert np.max(np.linalg.norm(fk[:, :3] - demo.poses["racket"][:, :3], axis=1)) < 1e-3
        assert np.ptp(demo.poses["racket"][:, 1]) > 0.1  # it really went along the path
        assert np.allclose(demo.landmarks["ball"][:3], rig.landmarks["ball"].pose[:3, 3])
        # The gizmo snapped back to the reached pose; the client saw the demo line.
        reached = rig.fk(app.q)["racket"][:3, 3]
        assert np.linalg.norm(reached - demo.poses["racket"][-1, :3]) < 0.01
        client.wait_for(lambda c: np.allclose(c.nodes[GIZMO]["position"], reached, atol=1e-6), 5.0)
        assert client.nodes["/demos/0"]["points"].size == (demo.n_samples - 1) * 6


def test_save_session_writes_a_file_load_session_reads(app, tmp_path):
    with HeadlessClient(app.url) as client:
        client.drag(GIZMO, _path(client, GIZMO, [0.05, -0.15, 0.0]))
        client.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
        client.set("Session name", "my strokes")
        client.click("Save session")
        client.wait_for(lambda c: _notified(c, "Saved my strokes.h5"), 10.0)
    loaded = load_session(tmp_path / "my strokes.h5")
    assert loaded.robot == "wam" and len(loaded.demonstrations) == 1
    assert np.array_equal(loaded.demonstrations[0].poses["racket"], app.session.demonstrations[0].poses["racket"])
    assert not app.session.dirty


def test_corrupted_upload_leaves_the_session_unchanged_and_shows_the_error(app):
    with HeadlessClient(app.url) as client:
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.12, 0.05]))
        client.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
        session, uids = app.session, [d.uid for d in app.session.demonstrations]
        data = bytearray(session_to_bytes(session))
        data[len(data) // 2:len(data) // 2 + 100] = b"\xff" * 100
        client.upload("Load session", "broken.h5", bytes(data))
        client.wait_for(lambda c: "Could not load broken.h5" in c.gui_value("Status"), 10.0)
        client.wait_for(lambda c: any(n["title"] == "Error" and "broken.h5" in n["body"]
                                      for n in c.notifications), 5.0)
        client.upload("Load session", "text.h5", b"not a session at all")
        client.wait_for(lambda c: "Could not load text.h5" in c.gui_value("Status"), 10.0)
        assert app.session is session and [d.uid for d in app.session.demonstrations] == uids
        assert "/demos/0" in client.nodes
        # A good upload replaces the session.
        other = load_session(app.store.file_of(session))
        other.remove_demonstration(0)
        client.upload("Load session", "empty.h5", session_to_bytes(other))
        client.wait_for(lambda c: "/demos/0" not in c.nodes, 10.0)
        assert app.session is not session and not app.session.demonstrations


def test_short_still_and_unrecorded_drags(app):
    with HeadlessClient(app.url) as client:
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.0001, 0.0], n=10))
        client.wait_for(lambda c: _notified(c, "moved only"), 10.0)
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.05, 0.0], n=3))
        client.wait_for(lambda c: _notified(c, "lasted"), 10.0)
        client.set("Record drags", False)
        # viser runs each callback in its thread pool: the drag's may overtake the checkbox's.
        client.wait_for(lambda c: not app.record_drags, 5.0)
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.1, 0.0], n=11))
        app.wait_idle()
        assert not app.session.demonstrations and not app.record_drags
        assert not np.allclose(app.q["j1"], app.rig.ready_q["j1"])  # the robot still followed


def test_start_stop_demonstration_joins_drags_and_trims_the_pause(app):
    with HeadlessClient(app.url) as client:
        client.click("Start demonstration")
        client.wait_for(lambda c: not c.find_gui("Stop demonstration")["disabled"], 5.0)
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.1, 0.0], n=11))
        threading.Event().wait(0.8)  # the person pauses between drags
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.0, 0.1], n=11))
        client.click("Stop demonstration")
        client.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
    assert len(app.session.demonstrations) == 1
    demo = app.session.demonstrations[0]
    assert 1.1 < demo.t[-1] < 1.6  # two 0.5 s drags, the 0.8 s pause cut to 0.2 s, a 0.3 s rest at the end
    assert np.ptp(demo.poses["racket"][:, 2]) > 0.07 and np.ptp(demo.poses["racket"][:, 1]) > 0.07


def test_two_tabs_one_recording_at_a_time(app):
    with HeadlessClient(app.url) as a, HeadlessClient(app.url) as b:
        path_a = _path(a, GIZMO, [0.0, 0.15, 0.0])
        drag_a = threading.Thread(target=a.drag, args=(GIZMO, path_a))
        drag_a.start()
        threading.Event().wait(0.3)
        b.drag(GIZMO, _path(b, GIZMO, [0.0, -0.2, -0.1], n=6))
        drag_a.join()
        a.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
        b.wait_for(lambda c: _notified(c, "Another tab is dragging"), 5.0)
        assert not _notified(a, "Another tab")
    assert len(app.session.demonstrations) == 1
    y = app.session.demonstrations[0].poses["racket"][:, 1]
    assert np.all(np.diff(y) > -1e-3)  # only tab A's monotone path, none of B's moves


def _demo_list(client: HeadlessClient) -> str:
    """The Demonstrations panel's list (its html element)."""
    return next(g["content"] for g in client.gui.values() if 'class="demo-entry"' in str(g.get("content", "")))


def test_demonstrations_panel_rename_disable_delete_replay(app):
    from teach_app.server.panels.demonstrations import entry_label, option_label

    with HeadlessClient(app.url) as client:
        for offset in ([0.0, 0.12, 0.0], [0.0, -0.12, 0.05]):
            client.drag(GIZMO, _path(client, GIZMO, offset, n=11))
        client.wait_for(lambda c: "/demos/1" in c.nodes, 10.0)
        first, second = app.session.demonstrations
        # The list says what each one is: name, duration and samples, on one line each.
        label = entry_label(1, second)
        assert label.startswith("2. demo 2 · ") and f"{second.t[-1]:.2f} s" in label \
            and f"{second.n_samples} samples" in label
        client.wait_for(lambda c: label in _demo_list(c) and entry_label(0, first) in _demo_list(c), 5.0)
        # The newest recording is the chosen one; the controls act on it.
        client.wait_for(lambda c: c.gui_value("Demonstration") == option_label(1, second), 5.0)
        assert list(client.find_gui("Demonstration")["options"]) == [option_label(0, first), option_label(1, second)]
        client.set("Name", "backhand")
        client.wait_for(lambda c: "2. backhand · " in _demo_list(c), 5.0)
        client.wait_for(lambda c: c.gui_value("Demonstration") == "2. backhand", 5.0)
        assert second.name == "backhand"
        client.set("Demonstration", option_label(0, first))
        client.wait_for(lambda c: c.gui_value("Name") == first.name, 5.0)
        client.set("Enabled", False)
        client.wait_for(lambda c: not app.session.demonstrations[0].enabled, 5.0)
        assert not app.session.demonstrations[0].enabled and app.session.dirty
        client.wait_for(lambda c: "not used" in _demo_list(c), 5.0)
        app.replay_demonstration(0, wait=True, speed=4.0)
        assert np.allclose([app.q[j] for j in app.rig.joint_names],
                           [first.joints[j][-1] for j in app.rig.joint_names])
        # Replay never looks like Delete: Delete is red, Replay never is.
        replay, delete = client.find_gui("Replay"), client.find_gui("Delete")
        assert delete["color"] == "red" and replay["color"] != "red" and delete["_icon_html"] != replay["_icon_html"]
        # A value the dropdown never offered is refused; nothing is deleted by it.
        client.set("Demonstration", "9. not there")
        time.sleep(0.3)
        assert client.gui_value("Demonstration") == option_label(0, first)
        client.click("Delete")
        client.wait_for(lambda c: "/demos/1" not in c.nodes, 5.0)
        assert [d.name for d in app.session.demonstrations] == ["backhand"]
        # Undo puts the same demonstration back where it was.
        client.wait_for(lambda c: c.find_gui("Undo delete (demo 1)")["visible"], 5.0)
        client.click("Undo delete (demo 1)")
        client.wait_for(lambda c: "/demos/1" in c.nodes, 5.0)
        assert app.session.demonstrations == [first, second] and app.undoable is None
        client.wait_for(lambda c: not c.find_gui("Undo delete (demo 1)")["visible"], 5.0)
        assert not app.session.dirty  # the undo is autosaved like the delete
        client.wait_for(lambda c: c.gui_value("Demonstration") == option_label(0, first), 5.0)  # the one back
    assert load_session(app.store.file_of(app.session)).demonstrations[0].uid == first.uid


def test_switching_robot_with_unsaved_changes_asks_first(app):
    with HeadlessClient(app.url) as client:
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.12, 0.0], n=11))
        client.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
        app.rename_demonstration(0, "kept")  # not autosaved: unsaved change
        client.set("Robot", "hoap3")
        client.wait_for(lambda c: any(g["type"] == "GuiModalMessage" for g in c.gui.values()), 5.0)
        assert app.robot == "wam"
        client.click("Discard changes and switch")
        client.wait_for(lambda c: "/gizmos/hoap3/spoon" in c.nodes and GIZMO not in c.nodes, 10.0)
        client.wait_for(lambda c: c.gui_value("Robot") == "hoap3", 5.0)
        assert app.robot == "hoap3"
        assert not app.session.demonstrations


def test_download_and_open_a_saved_session(app, tmp_path):
    from teach_app.session import session_from_bytes

    with HeadlessClient(app.url) as client:
        client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.12, 0.0], n=11))
        client.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
        client.click("Download session")
        client.wait_for(lambda c: len(c.downloads) == 1, 10.0)
        (name, data), = client.downloads.items()
        assert name.endswith(".h5")
        downloaded = session_from_bytes(data)
        assert [d.uid for d in downloaded.demonstrations] == [d.uid for d in app.session.demonstrations]
        saved = app.save_session("first")
        app.new_session(discard=True)
        client.wait_for(lambda c: "/demos/0" not in c.nodes, 10.0)
        client.wait_for(lambda c: "first" in c.find_gui("Saved sessions")["options"], 10.0)
        client.set("Saved sessions", "first")
        client.click("Open session")
        client.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
    assert saved == tmp_path / "first.h5" and len(app.session.demonstrations) == 1
    assert app.store.file_of(app.session) == saved


def test_opens_on_the_example_session_and_never_writes_into_it(tmp_path):
    with running_app(robot="wam", sessions_dir=tmp_path) as app:
        example = SHIPPED_SESSIONS_DIR / "wam_strokes.h5"  # the shipped example the app opens on
        assert example.is_file() and len(app.session.demonstrations) >= 3
        before = example.read_bytes()
        rig = load_rig("wam")
        demo = app.session.demonstrations[0]  # made by a scripted drag through the real IK
        q = {j: demo.joints[j][-1] for j in rig.joint_names}
        assert np.linalg.norm(rig.fk(q)["racket"][:3, 3] - demo.poses["racket"][-1, :3]) < 1e-3
        with HeadlessClient(app.url) as client:
            assert {"/demos/0", "/demos/1", "/demos/2"} <= set(client.nodes)
            n = len(app.session.demonstrations)
            client.drag(GIZMO, _path(client, GIZMO, [0.0, 0.1, 0.0], n=11))
            client.wait_for(lambda c: f"/demos/{n}" in c.nodes, 10.0)
            app.wait_idle()
        own = app.store.file_of(app.session)
        assert own is not None and own != example and own.parent == tmp_path
    assert example.read_bytes() == before
    assert len(load_session(own).demonstrations) == n + 1


def test_cli_reports_a_busy_port_and_stops_cleanly_on_ctrl_c(tmp_path):
    import signal
    import socket
    import subprocess
    import sys

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.Popen([sys.executable, "-m", "teach_app", "--port", str(port), "--new",
                                 "--sessions-dir", str(tmp_path)], stdout=subprocess.PIPE, text=True)
        try:
            url, lines = served_url(proc)
            assert f"port {port} is busy" in "".join(lines)
            assert url.startswith("http://127.0.0.1:") and url != f"http://127.0.0.1:{port}"
            with HeadlessClient(url) as client:
                assert "/gizmos/wam/racket" in client.nodes
        finally:
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "stopping" in out


def test_a_panel_gizmo_is_routed_through_the_drag_worker_in_order(app):
    seen = []
    handle = app.server.scene.add_transform_controls("/gizmos/start", position=(0.5, 0.0, 1.0))
    app.add_gizmo(handle, lambda ev: seen.append((ev.phase, tuple(np.round(ev.position, 6)))))
    with HeadlessClient(app.url) as client:
        path = _path(client, "/gizmos/start", [0.1, 0.0, 0.0], n=5)
        client.drag("/gizmos/start", path)
        client.wait_for(lambda c: len(seen) == 7, 5.0)
    assert [p for p, _ in seen] == ["start"] + ["update"] * 5 + ["end"]
    assert np.allclose([x for p, x in seen if p == "update"], path)
    assert not app.session.demonstrations
