"""``teach-app bench page``: what a drag costs the page -- bytes per update, and frames per second
in headless chromium.

Traffic (always): a :class:`~teach_app.testing.HeadlessClient` drags the effector gizmo of each
robot (41 updates, 50 ms apart, recording off) while a second client watches; every websocket
frame each receives during the drag is counted: frames, messages by type and bytes (on the wire
and before zstd) per gizmo update. The dragging tab gets one frame per update with the joint
frames that moved (the robot's arm: 7 WAM joints, 4 of HOAP-3's); the other tab also gets the
gizmo's pose.

Frames per second (``--browser``, needs Debian's chromium and playwright): the page in headless
chromium (SwiftShader) with the WAM, ``requestAnimationFrame`` callbacks and WebGL renders
(``clear`` calls of the scene's canvas, a few per render) counted per second, in turns over ``--rounds`` rounds:
idle; a mouse drag of the racket gizmo (IK, the robot moves, joint frames come back); a mouse
drag of the start gizmo (the same pointer work, nothing comes back); the robot moved by the
server at 20 Hz without the mouse (the traffic alone); then, shadows off (the View panel's
"Shadows"), idle and the robot moved by the server again. Target: a racket drag at least 80% of idle's
frames per second, or -- the page renders on demand (viser draws only when something changed,
so idle is the browser's own rate) and a start-gizmo drag, with no traffic at all, is no
faster than a racket drag -- the renderer alone is the limit.
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import threading
import time
from typing import Any

import numpy as np

from teach_app.bench import report
from teach_app.testing import HeadlessClient, running_app
from teach_app.testing.browser import CHROMIUM, FLAGS
from teach_app.testing.browser import project as _project

EFFECTORS = {"wam": "racket", "hoap3": "spoon"}
N_UPDATES = 41
TARGET_DRAG_SHARE = 0.8

#: Counts renders (``clear`` calls of a drawn canvas) from page load on.
_RENDERS = """
window.__raf = 0; window.__renders = 0;
for (const proto of [WebGLRenderingContext.prototype, WebGL2RenderingContext.prototype]) {
  const clear = proto.clear;
  proto.clear = function (mask) { if (this.canvas && this.canvas.width > 0) window.__renders++; return clear.call(this, mask); };
}
"""
#: Counts animation frames from now on (started once the page is laid out: playwright's
#: element queries wait on a page that runs its own animation loop from the start).
_FRAMES = "(function tick() { window.__raf++; requestAnimationFrame(tick); })()"


class CountingClient(HeadlessClient):
    """A headless client that logs ``(wire bytes, raw bytes, [(type, name)])`` of every frame
    received while :attr:`counting` is set."""

    def __init__(self, url: str) -> None:
        self.log: list[tuple[int, int, list[tuple[str, str]]]] = []
        self.counting = False
        super().__init__(url)

    def _received(self, frame: bytes, messages: list[dict[str, Any]]) -> None:
        if self.counting:
            self.log.append((len(frame), int.from_bytes(frame[0:8], "little"),
                             [(m.get("type", ""), str(m.get("name", ""))) for m in messages]))


def traffic_rows(robot: str) -> list[dict[str, Any]]:
    """Bytes, frames and messages per drag update for the dragging tab and another tab."""
    effector = EFFECTORS[robot]
    with running_app(robot=robot, new=True, sessions_dir=tempfile.mkdtemp()) as app, \
            CountingClient(app.url) as dragging, CountingClient(app.url) as other:
        name = f"/gizmos/{robot}/{effector}"
        time.sleep(0.5)
        start = dragging.nodes[name]["position"]
        path = start + np.linspace(0.0, 1.0, N_UPDATES)[:, None] * [0.0, 0.06, 0.04]
        app.set_record_drags(False)
        dragging.counting = other.counting = True
        dragging.drag(name, path)
        app.wait_idle()
        time.sleep(0.3)
        dragging.counting = other.counting = False
        joints = len(app.scene.robot.joint_names)
    rows = []
    for who, client in (("dragging tab", dragging), ("other tab", other)):
        kinds = collections.Counter(kind for _, _, msgs in client.log for kind, _ in msgs)
        rows.append({"measure": f"{robot} drag, {who}", "frames per update": len(client.log) / N_UPDATES,
                     "messages per update": sum(kinds.values()) / N_UPDATES,
                     "bytes per update": sum(f[0] for f in client.log) / N_UPDATES,
                     "raw bytes per update": sum(f[1] for f in client.log) / N_UPDATES,
                     "joint frames per update": kinds.get("SetOrientationMessage", 0) / N_UPDATES
                     - (kinds.get("SetPositionMessage", 0) / N_UPDATES),  # the gizmo's pose comes as a pair
                     "robot joints": joints, "types": dict(kinds)})
    return rows


def browser_rows(seconds: float, rounds: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Frames and renders per second of the page in each condition (see the module docstring)."""
    from playwright import sync_api

    if CHROMIUM is None:
        raise SystemExit("bench page --browser needs Debian's chromium (apt-get install -y chromium)")
    with running_app(robot="wam", new=True, sessions_dir=tempfile.mkdtemp()) as app, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.add_init_script(_RENDERS)
            page.goto(app.url)
            deadline = time.monotonic() + 60
            while len(app.server.get_clients()) < 1 and time.monotonic() < deadline:
                time.sleep(0.1)
            canvas = page.locator("canvas:not([width=\"0\"])").first
            canvas.wait_for(state="visible", timeout=60_000)
            page.get_by_text("Record drags").first.wait_for(timeout=60_000)
            time.sleep(3.0)
            box = canvas.bounding_box()
            page.evaluate(_FRAMES)
            client = next(iter(app.server.get_clients().values()))
            app.set_record_drags(False)
            gizmo = app.scene.effector_gizmos["racket"]
            start = app.reproducing.start_gizmo
            stop = threading.Event()

            def mouse_drag(handle: Any, axis: np.ndarray) -> None:
                origin = np.asarray(handle.position, dtype=float)
                grab = _project(client.camera, origin + 0.9 * float(handle.scale) * axis, box["width"], box["height"])
                x0, y0 = box["x"] + grab[0], box["y"] + grab[1]
                page.mouse.move(x0, y0)
                page.mouse.down()
                k = 0
                while not stop.is_set():
                    k += 1
                    page.mouse.move(x0 + 25 * np.sin(k / 4), y0 + 15 * np.sin(k / 6))
                page.mouse.up()

            def server_motion() -> None:
                q0 = dict(app.q)
                k = 0
                while not stop.is_set():
                    k += 1
                    app.show_joints({j: v + 0.15 * np.sin(k / 8 + i) for i, (j, v) in enumerate(q0.items())},
                                    snap=False)
                    app.server.flush()
                    stop.wait(0.05)
                app.show_joints(q0)

            R = np.asarray(app.reached["racket"])[:3, :3]
            conditions = {"idle": None,
                          "racket drag (mouse, IK)": lambda: mouse_drag(gizmo, R[:, 1]),
                          "start-gizmo drag (mouse, no traffic)": lambda: mouse_drag(start, np.array([0.0, 1.0, 0.0])),
                          "robot moved by the server, 20 Hz": server_motion}
            samples: dict[str, list[tuple[float, float]]] = {c: [] for c in conditions}
            updates = {c: 0 for c in conditions}
            plan = [(label, action) for _ in range(rounds) for label, action in conditions.items()]
            # Then without shadows (the View panel's "Shadows" off), once switched: switching
            # back and forth recompiles the page's shaders, which in SwiftShader costs seconds.
            off = {"idle, no shadows": None, "robot moved by the server, 20 Hz, no shadows": server_motion}
            samples.update({c: [] for c in off})
            updates.update({c: 0 for c in off})
            plan += [("switch shadows off", None)] + [(label, action) for _ in range(rounds) for label, action in off.items()]
            for label, action in plan:
                if label == "switch shadows off":
                    app.server.scene.configure_default_lights(True, cast_shadow=False)
                    time.sleep(8.0)
                    continue
                if "mouse" in label:  # a grab that missed orbited the camera: aim from the start view
                    app.reset_view(client)
                    time.sleep(1.5)
                stop.clear()
                handled = app._worker.handled
                f0, r0 = page.evaluate("[window.__raf, window.__renders]")
                t0 = time.perf_counter()
                if action is None:
                    time.sleep(seconds)
                else:
                    timer = threading.Timer(seconds, stop.set)
                    timer.start()
                    action()
                    timer.join()
                f1, r1 = page.evaluate("[window.__raf, window.__renders]")
                dt = time.perf_counter() - t0
                samples[label].append(((f1 - f0) / dt, (r1 - r0) / dt))
                updates[label] += app._worker.handled - handled
                time.sleep(1.0)
        finally:
            browser.close()
    rows = {}
    for label, values in samples.items():
        fps, renders = np.array(values).T
        rows[label] = {"measure": f"page: {label}", "frames per s": float(np.median(fps)),
                       "canvas clears per s": float(np.median(renders)), "gizmo updates": updates[label]}
    drag, idle = rows["racket drag (mouse, IK)"], rows["idle"]["frames per s"]
    drag["share of idle"] = drag["frames per s"] / idle if idle > 0 else float("nan")
    drag["target share"] = TARGET_DRAG_SHARE
    drag["met"] = drag["share of idle"] >= TARGET_DRAG_SHARE
    free = rows["start-gizmo drag (mouse, no traffic)"]
    moved, moved_off = rows["robot moved by the server, 20 Hz"], rows["robot moved by the server, 20 Hz, no shadows"]
    extra = {"renderer is the limit": bool(free["frames per s"] <= 1.2 * drag["frames per s"]),
             "ms per frame (racket drag)": 1e3 / max(drag["frames per s"], 1e-9),
             "ms per frame (robot moved)": 1e3 / max(moved["frames per s"], 1e-9),
             "ms per frame (robot moved, no shadows)": 1e3 / max(moved_off["frames per s"], 1e-9)}
    return list(rows.values()), extra


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench page", description=__doc__.splitlines()[0])
    parser.add_argument("--browser", action="store_true", help="also measure frames per second in headless chromium")
    parser.add_argument("--seconds", type=float, default=6.0, help="seconds per condition and round (default 6)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the four conditions (default 3)")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    rows = traffic_rows("wam") + traffic_rows("hoap3")
    extra: dict[str, Any] = {}
    if args.browser:
        page_rows, extra = browser_rows(args.seconds, args.rounds)
        rows += page_rows
    report("page: traffic per drag update, frames per second in chromium", rows, extra=extra, json_path=args.json)
    return 0
