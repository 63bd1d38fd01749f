"""The page trusts no client: foreign origins, values the page did not offer, unbounded uploads,
notes as markup, tabs that close while recording, floods of gizmo updates, and the learner
process outliving a killed server."""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import viser
import websockets.exceptions
import websockets.sync.client

from teach_app.bench.session import synthetic_session
from teach_app.server.drags import EventWorker, GizmoEvent
from teach_app.session import save_session, session_to_bytes
from teach_app.testing import HeadlessClient, running_app, served_url

GIZMO = "/gizmos/wam/racket"
BALL = "/landmarks/ball"
CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (2.0, -2.0, 1.5),
          "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
          "look_at": (0.0, 0.0, 0.5), "up_direction": (0.0, 0.0, 1.0)}


@pytest.fixture()
def app(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path / "sessions") as server:
        yield server


def _raw_connection(url: str, origin: str | None) -> tuple[int, int | None]:
    """(frames received in 1.5 s, close code) of a bare websocket sending ``origin``."""
    ws_url = url.replace("http://", "ws://")
    frames = 0
    try:
        with websockets.sync.client.connect(ws_url, subprotocols=[f"viser-v{viser.__version__}"], origin=origin,
                                            open_timeout=5, max_size=None) as ws:
            ws.send(msgspec.msgpack.encode(CAMERA))
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                try:
                    ws.recv(timeout=max(0.01, deadline - time.monotonic()))
                    frames += 1
                except TimeoutError:
                    break
    except websockets.exceptions.ConnectionClosed as exc:
        return frames, exc.rcvd.code if exc.rcvd is not None else None
    return frames, None


def _notified(client: HeadlessClient, text: str, since: int = 0) -> bool:
    return any(text in n["body"] for n in client.notifications[since:])


def test_a_foreign_page_receives_no_scene_or_gui_data(app):
    for origin in ("http://evil.example", f"http://evil.example:{app.port}", "null",
                   f"http://127.0.0.1:{app.port + 1}", f"https://127.0.0.1:{app.port}"):
        assert _raw_connection(app.url, origin) == (0, 1008), origin
    assert app.guard.refused_origins[:2] == ["http://evil.example", f"http://evil.example:{app.port}"]
    # The page's own origin (by any loopback name), and programs sending none, are served.
    for url, origin in ((app.url, ""), (app.url.replace("127.0.0.1", "localhost"), ""), (app.url, None)):
        with HeadlessClient(url, origin=origin) as client:
            assert GIZMO in client.nodes


def test_allow_origin_admits_a_chosen_page(tmp_path):
    with running_app(robot="wam", new=True, sessions_dir=tmp_path, allow_origins=["http://lab.example:9000"]) as app:
        with HeadlessClient(app.url, origin="http://lab.example:9000") as client:
            assert GIZMO in client.nodes
        assert _raw_connection(app.url, "http://lab.example:9001") == (0, 1008)
    with running_app(robot="wam", new=True, sessions_dir=tmp_path, allow_origins=["*"]) as app:
        with HeadlessClient(app.url, origin="http://anything.example") as client:
            assert GIZMO in client.nodes


def test_open_session_opens_only_sessions_listed_in_the_folder(app, tmp_path):
    outside = tmp_path / "outside.h5"
    save_session(synthetic_session("wam", n_demos=2, n_samples=40), outside)
    before = outside.read_bytes()
    session = app.session
    with HeadlessClient(app.url) as client:
        n = len(client.notifications)
        client.set("Saved sessions", str(outside))  # not one of the dropdown's options
        client.wait_for(lambda c: _notified(c, "refused a value", n), 5.0)
        # The tab is told the server's value again; Open session opens that one, not the path.
        client.wait_for(lambda c: c.gui_value("Saved sessions") != str(outside), 5.0)
        client.click("Open session")
        time.sleep(0.5)
        assert app.store.file_of(app.session) != outside.resolve()
    session = app.session
    assert not app.open_saved_session(str(outside)) and not app.open_saved_session("../outside")
    assert app.session is session
    assert outside.read_bytes() == before and not (tmp_path / "outside.h5.bak").exists()
    # A listed session opens.
    app.new_session(discard=True)
    app.session.add_demonstration(**_demo(app))
    listed = app.save_session("listed")
    app.new_session(discard=True)
    with HeadlessClient(app.url) as client:
        client.wait_for(lambda c: "listed" in c.find_gui("Saved sessions")["options"], 5.0)
        client.set("Saved sessions", "listed")
        client.click("Open session")
        client.wait_for(lambda c: app.store.file_of(app.session) == listed and len(app.session.demonstrations) == 1, 10.0)
    # The command line's (trusted) path still opens a file anywhere.
    assert app.open_session(outside) and len(app.session.demonstrations) == 2


def _demo(app) -> dict:
    t = np.arange(20) * 0.01
    pose = np.tile(np.r_[app.reached["racket"][:3, 3], 1.0, 0.0, 0.0, 0.0], (20, 1))
    pose[:, 0] += np.linspace(0, 0.1, 20)
    return {"t": t, "poses": {"racket": pose}, "joints": {}, "landmarks": {}}


def test_values_the_page_did_not_offer_are_refused(app):
    with HeadlessClient(app.url) as client:
        def raw(label: str, updates: dict) -> None:
            client.send({"type": "GuiUpdateMessage", "uuid": client.find_gui(label)["uuid"], "updates": updates})

        raw("Stop demonstration", {"value": True})          # disabled: nothing is being recorded
        raw("Stop demonstration", {"disabled": False})      # only values, never props
        raw("Record drags", {"value": "yes"})               # a checkbox takes a bool
        raw("Session name", {"value": "x" * 20_000})        # bounded text
        raw("Model frame", {"value": "/etc/passwd"})        # a dropdown takes its options
        client.set("Choose states by BIC", False)
        client.wait_for(lambda c: not c.find_gui("States")["disabled"], 5.0)
        raw("States", {"value": 10**6})                     # out of the slider's range
        raw("States", {"value": float("nan")})
        client.wait_for(lambda c: app.guard.refused_values >= 7, 5.0)
        time.sleep(0.3)
    assert app.modeling.n_states != 10**6 and not app.recording
    panel = next(p for p in app.panels if hasattr(p, "stop") and hasattr(p, "start"))
    assert panel.stop.disabled
    assert not any("No demonstration is being recorded" in n["body"] for n in client.notifications)


def test_uploads_are_bounded_while_they_arrive(app):
    gui = app.server.gui
    with HeadlessClient(app.url) as client:
        button = client.find_gui("Load session")["uuid"]
        client.send({"type": "FileTransferStartUpload", "source_component_uuid": button, "transfer_uuid": "big",
                     "filename": "big.h5", "mime_type": "", "part_count": 600, "size_bytes": 300 * 2**20})
        client.wait_for(lambda c: _notified(c, "upload limit"), 5.0)
        assert gui._current_file_upload_states == {}
        # A transfer that sends more than it declared is dropped at the first part too many.
        client.send({"type": "FileTransferStartUpload", "source_component_uuid": button, "transfer_uuid": "liar",
                     "filename": "liar.h5", "mime_type": "", "part_count": 3, "size_bytes": 1000})
        client.send({"type": "FileTransferPart", "source_component_uuid": button, "transfer_uuid": "liar",
                     "part_index": 0, "content": bytes(600)})
        client.send({"type": "FileTransferPart", "source_component_uuid": button, "transfer_uuid": "liar",
                     "part_index": 1, "content": bytes(4 * 2**20)})
        client.wait_for(lambda c: _notified(c, "more bytes than it declared"), 5.0)
        assert gui._current_file_upload_states == {}
        # A good upload still works.
        good = synthetic_session("wam", n_demos=1, n_samples=30)
        client.upload("Load session", "good.h5", session_to_bytes(good))
        client.wait_for(lambda c: len(app.session.demonstrations) == 1, 10.0)


def test_notes_and_names_are_shown_as_text_in_the_model_panel(app, tmp_path):
    from teach_app.learning.fitting import fit_frames, store_results

    session = synthetic_session("wam", n_demos=3, n_samples=60, seed=2)
    session.rename_demonstration(0, "<img src=x onerror=alert(1)>")
    store_results(session, fit_frames(session, candidates=range(2, 4)))
    frame = next(iter(session.models))
    session.models[frame].settings["notes"] = ["<script>alert(1)</script> was left out"]
    path = tmp_path / "evil.h5"
    save_session(session, path)
    with HeadlessClient(app.url) as client:
        assert app.open_session(path)
        client.wait_for(lambda c: any("was left out" in str(e.get("_markdown", "")) for e in c.gui.values()), 20.0)
        shown = [str(e.get("_markdown", "")) for e in client.gui.values() if "was left out" in str(e.get("_markdown", ""))]
    assert shown and all("<script>" not in s and "&lt;script&gt;" in s for s in shown)


def test_a_tab_that_closes_while_recording_releases_the_recording(app):
    a = HeadlessClient(app.url)
    a.click("Start demonstration")
    a.wait_for(lambda c: app.recording, 5.0)
    start = a.nodes[GIZMO]["position"]
    a.drag(GIZMO, start + np.linspace(0, 1, 11)[:, None] * [0.0, 0.1, 0.05])
    app.wait_idle()
    a.close()
    deadline = time.monotonic() + 15.0  # the server hears of the close on its own schedule (a loaded CI)
    while app.recording and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not app.recording
    assert len(app.session.demonstrations) == 1  # what the closed tab recorded is kept
    with HeadlessClient(app.url) as b:
        start = b.nodes[GIZMO]["position"]
        b.drag(GIZMO, start + np.linspace(0, 1, 21)[:, None] * [0.0, -0.12, 0.05])
        b.wait_for(lambda c: len(app.session.demonstrations) == 2, 10.0)
        assert not _notified(b, "Another tab")


FLOOD = r"""
import sys, time
import numpy as np
from teach_app.testing import HeadlessClient
url, seconds = sys.argv[1], float(sys.argv[2])
with HeadlessClient(url) as c:
    nodes = [(name, c.nodes[name]) for name in ("/gizmos/wam/racket", "/landmarks/ball")]
    print("flooding", flush=True)
    t0, i = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        name, node = nodes[i % 2]
        p = node["position"] + 0.02 * np.sin(i / 50.0)
        c.send({"type": "TransformControlsUpdateMessage", "name": name, "owner": node.get("owner", ""),
                "wxyz": tuple(map(float, node["wxyz"])), "position": tuple(map(float, p))})
        i += 1
        delay = t0 + i / 2000.0 - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    print(f"{i / (time.perf_counter() - t0):.0f}", flush=True)
"""


def test_a_button_answers_during_a_flood_of_two_gizmos(app):
    """2000 updates/s (from another process, like a browser) alternating between the hand's
    and the ball's gizmo: with consecutive-only coalescing the queue grew and a button took
    seconds; per-gizmo coalescing keeps the answer under 200 ms."""
    flood = subprocess.Popen([sys.executable, "-c", FLOOD, app.url, "6"], stdout=subprocess.PIPE, text=True)
    try:
        assert flood.stdout.readline().strip() == "flooding"
        with HeadlessClient(app.url) as user:
            time.sleep(1.0)
            latencies = []
            for label, answer in [("Start demonstration", "Recording"), ("Stop demonstration", "")] * 3:
                n = len(user.notifications)
                started = time.perf_counter()
                user.click(label)
                user.wait_for(lambda c: len(c.notifications) > n and answer in c.notifications[-1]["body"], 10.0)
                latencies.append(time.perf_counter() - started)
        rate = float(flood.stdout.readline())
    finally:
        flood.kill()
        flood.wait()
    assert rate > 1800
    assert statistics.median(latencies) < 0.2, latencies
    assert app._worker.coalesced > 1000


def test_the_drag_worker_coalesces_per_gizmo_and_keeps_starts_and_ends_in_order():
    gate, handled = threading.Event(), []

    def handler(ev: GizmoEvent) -> None:
        gate.wait(5.0)
        handled.append((ev.phase, ev.name, float(ev.position[0])))

    worker = EventWorker(handler, name="test-drags")
    try:
        def ev(phase: str, name: str, x: float) -> GizmoEvent:
            return GizmoEvent(phase, name, 1, time.perf_counter(), np.array([x, 0.0, 0.0]), np.array([1.0, 0, 0, 0]))

        worker.submit(ev("start", "A", -1.0))  # the worker blocks on it
        time.sleep(0.1)
        for i in range(1000):
            worker.submit(ev("update", "A" if i % 2 == 0 else "B", float(i)))
        worker.submit(ev("end", "A", 1000.0))
        worker.submit(ev("update", "A", 1001.0))  # after the end: not merged into the update before it
        gate.set()
        assert worker.drain(5.0)
    finally:
        worker.stop()
    assert handled == [("start", "A", -1.0), ("update", "A", 998.0), ("update", "B", 999.0),
                       ("end", "A", 1000.0), ("update", "A", 1001.0)]
    assert worker.coalesced == 998


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to find the learner process")
def test_the_learner_process_ends_when_the_server_is_killed(tmp_path):
    session = tmp_path / "fit_me.h5"  # its model was not fitted on its demonstrations: a fit starts
    save_session(synthetic_session("wam", n_demos=3, n_samples=60), session)
    proc = subprocess.Popen([sys.executable, "-m", "teach_app", "serve", "--port", "0", "--session", str(session),
                             "--sessions-dir", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        served_url(proc)
        deadline = time.monotonic() + 30
        learners: list[int] = []
        while not learners and time.monotonic() < deadline:
            learners = [p for p in _children(proc.pid)
                        if b"multiprocessing" in Path(f"/proc/{p}/cmdline").read_bytes()]
            time.sleep(0.1)
        assert learners, "no learner process found"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    deadline = time.monotonic() + 5.0
    while any(map(_running, learners)) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [p for p in learners if _running(p)]
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert alive == [], "the learner outlived the killed server"
