"""teach_app.testing.HeadlessClient against a plain viser server (the protocol, not the app)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import viser

from teach_app.testing import HeadlessClient


@pytest.fixture()
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _url(s: viser.ViserServer) -> str:
    return f"http://127.0.0.1:{s.get_port()}"


def test_scene_replay_binary_arrays_and_live_updates(server):
    points = np.random.default_rng(0).normal(size=(50, 2, 3)).astype(np.float32)
    server.scene.add_line_segments("/demos/0", points=points, colors=(255, 0, 0))
    frame = server.scene.add_frame("/robot/link", position=(0.0, 0.0, 1.0))
    child = server.scene.add_frame("/robot/link/child", position=(0.5, 0.0, 0.0))
    with HeadlessClient(_url(server)) as client:
        nodes = client.nodes
        assert nodes["/demos/0"]["type"] == "LineSegmentsMessage"
        assert np.array_equal(nodes["/demos/0"]["points"].reshape(50, 2, 3), points)
        assert np.allclose(client.world_transform("/robot/link/child")[:3, 3], [0.5, 0.0, 1.0])
        frame.wxyz = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))  # 90 deg about z
        client.wait_for(lambda c: abs(c.nodes["/robot/link"]["wxyz"][0] - np.cos(np.pi / 4)) < 1e-9, 5.0)
        assert np.allclose(client.world_transform("/robot/link/child")[:3, 3], [0.0, 0.5, 1.0])
        child.remove()
        client.wait_for(lambda c: "/robot/link/child" not in c.nodes, 5.0)
        with pytest.raises(TimeoutError):
            client.wait_for(lambda c: "/nothing" in c.nodes, 0.3)


def test_drag_sends_start_updates_every_50_ms_and_end(server):
    gizmo = server.scene.add_transform_controls("/gizmos/test/hand", position=(0.1, 0.2, 0.3))
    events: list[tuple[str, float, tuple]] = []
    done = threading.Event()

    @gizmo.on_update
    async def _(event: viser.TransformControlsEvent) -> None:
        events.append((event.phase, time.perf_counter(), tuple(event.target.position)))
        if event.phase == "end":
            done.set()

    path = np.linspace([0.1, 0.2, 0.3], [0.3, 0.2, 0.3], 11)
    with HeadlessClient(_url(server)) as client:
        client.drag("/gizmos/test/hand", path)
        assert done.wait(5.0)
        assert np.allclose(client.nodes["/gizmos/test/hand"]["position"], path[-1])
        with pytest.raises(LookupError, match="no gizmo"):
            client.drag("/gizmos/none", path)
    phases = [e[0] for e in events]
    assert phases == ["start"] + ["update"] * 11 + ["end"]
    assert np.allclose([e[2] for e in events[1:-1]], path)
    gaps = np.diff([e[1] for e in events[1:-1]])
    assert 0.04 < np.median(gaps) < 0.06
    assert np.allclose(gizmo.position, path[-1])


def test_click_set_upload_and_download(server):
    clicked, uploaded = threading.Event(), {}
    button = server.gui.add_button("Save session")
    check = server.gui.add_checkbox("Record drags", True)
    with server.gui.add_folder("Demo A"):
        server.gui.add_button("Delete")
    with server.gui.add_folder("Demo B"):
        delete_b = server.gui.add_button("Delete")
    upload = server.gui.add_upload_button("Load session")

    @button.on_click
    def _(event: viser.GuiEvent) -> None:
        event.client.send_file_download("s.h5", b"\x89HDF" * 300_000)
        clicked.set()

    @upload.on_upload
    def _(event: viser.GuiEvent) -> None:
        uploaded["file"] = (upload.value.name, upload.value.content)

    deleted = threading.Event()
    delete_b.on_click(lambda _: deleted.set())
    data = bytes(range(256)) * 5000  # 1.28 MB: three 512 KiB parts
    with HeadlessClient(_url(server)) as client:
        client.set("Record drags", False)
        client.click("Save session")
        assert clicked.wait(5.0)
        client.wait_for(lambda c: "s.h5" in c.downloads, 10.0)
        assert client.downloads["s.h5"] == b"\x89HDF" * 300_000
        with pytest.raises(LookupError, match="within"):
            client.click("Delete")
        client.click("Delete", within="Demo B")
        assert deleted.wait(5.0)
        client.upload("Load session", "x.h5", data)
        deadline = time.monotonic() + 10
        while "file" not in uploaded and time.monotonic() < deadline:
            time.sleep(0.02)
    assert check.value is False
    assert uploaded["file"] == ("x.h5", data)


def test_a_second_client_sees_what_the_first_one_changed(server):
    check = server.gui.add_checkbox("Record drags", True)
    with HeadlessClient(_url(server)) as a, HeadlessClient(_url(server)) as b:
        a.set("Record drags", False)
        b.wait_for(lambda c: c.gui_value("Record drags") is False, 5.0)
    assert check.value is False


def test_click_waits_for_a_button_that_follows_its_dialog(server):
    clicked = threading.Event()

    def open_dialog() -> None:
        time.sleep(0.3)  # the button arrives after the client has been told to click it
        server.gui.add_button("Discard changes and switch").on_click(lambda _: clicked.set())

    with HeadlessClient(_url(server)) as client:
        threading.Thread(target=open_dialog, daemon=True).start()
        client.click("Discard changes and switch", timeout=5.0)
        assert clicked.wait(5.0)
        started = time.monotonic()
        with pytest.raises(LookupError, match="0 GUI elements labelled 'Never shown'"):
            client.click("Never shown", timeout=0.3)
        assert time.monotonic() - started < 3.0
