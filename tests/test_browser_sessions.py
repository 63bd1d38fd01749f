"""Issue 16 in a real browser (Debian chromium + playwright), with the mouse: a demonstration
recorded by dragging the gizmo (a grab of a rotation ring is refused while only the path is
learned), Delete and Undo, Save, the robot switch in the Robot dropdown (the previous robot's
scene gone, the name box its own, a Save over the WAM session asking first) and Open. One
test: each step costs seconds of SwiftShader rendering."""

from __future__ import annotations

import time

import numpy as np
import pytest

from teach_app.session import load_session
from teach_app.testing import running_app
from teach_app.testing.browser import drag_along
from test_browser import CHROMIUM, FLAGS, _wait, close_toasts

pytestmark = [pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt-get install -y chromium)")]


def _mouse_drag_records(page, app, box, effector: str) -> None:
    """Grab an arrow of ``effector``'s gizmo with the mouse and pull it along, until a drag
    records a demonstration (a grab may miss the arrow: then the next axis)."""
    n = len(app.session.demonstrations)
    client = next(iter(app.server.get_clients().values()))
    gizmo = app.scene.effector_gizmos[effector]
    R = np.array(app.reached[effector])[:3, :3] if app.rig.effector_specs[effector].mode != "position" else np.eye(3)
    origin = np.asarray(gizmo.position)
    for axis, at in ((1, 0.9), (2, 0.9), (0, 0.9), (1, 0.75)):  # along an arrow, beyond the rings (~0.65)
        drag_along(page, client.camera, box, origin, gizmo.scale * R[:, axis], grab=at, tip=1.3, pixels=15.0, moves=4)
        try:
            _wait(lambda: len(app.session.demonstrations) > n, 6.0, "a recorded demonstration")
            return
        except AssertionError:
            continue
    raise AssertionError(f"no mouse drag of the {effector} gizmo recorded a demonstration; status: {app.status}")


def _row(page, label: str):
    """The page's row (label + input) of the GUI element labelled ``label``."""
    return page.locator("div.mantine-Flex-root", has=page.locator(f"label:text-is('{label}')")).first


def _choose(page, label: str, option: str) -> None:
    _row(page, label).locator("input").first.click()
    page.get_by_role("option", name=option, exact=True).click()


def test_record_delete_undo_save_switch_and_open_with_the_mouse(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(app.url)
            _wait(lambda: len(app.server.get_clients()) == 1, 30.0, "the page to connect")
            canvas = page.locator("canvas:not([width=\"0\"])").first
            canvas.wait_for(state="visible", timeout=30_000)
            page.get_by_text("Record drags").first.wait_for(timeout=30_000)
            time.sleep(1.5)
            box = canvas.bounding_box()
            # Position only: a grab that catches a rotation ring is then refused (the hand did
            # not move), and the next grab is tried.
            app.modeling.set_k(orientation=False)

            # A demonstration by a mouse drag of the racket gizmo.
            _mouse_drag_records(page, app, box, "racket")
            demo = app.session.demonstrations[0]
            assert demo.source == "drag" and np.ptp(demo.poses["racket"][:, :3], axis=0).max() > 0.01
            close_toasts(page, sync_api)
            # The list says what it is on one line; it is the chosen one: Delete, then Undo.
            entry = page.locator(".demo-entry").first
            entry.wait_for(timeout=20_000)
            assert f"1. {demo.name} · " in entry.inner_text() and f"{demo.n_samples} samples" in entry.inner_text()
            page.get_by_role("button", name="Delete").first.click()
            _wait(lambda: not app.session.demonstrations, 20.0, "the delete")
            page.get_by_role("button", name=f"Undo delete ({demo.name})").click()
            _wait(lambda: app.session.demonstrations == [demo], 20.0, "the undo")

            # Save it by name.
            name_box = _row(page, "Session name").locator("input")
            name_box.fill("strokes")
            _wait(lambda: app.server.gui is not None and _value(app, "Session name") == "strokes", 10.0, "the name")
            page.get_by_role("button", name="Save session").click()
            _wait(lambda: (tmp_path / "strokes.h5").is_file(), 20.0, "strokes.h5")
            assert load_session(tmp_path / "strokes.h5").demonstrations[0].uid == demo.uid

            # Switch robot in the page: only HOAP-3's scene is left, and the name box is its own.
            _choose(page, "Robot", "hoap3")
            _wait(lambda: app.robot == "hoap3", 30.0, "the switch")
            _wait(lambda: not [n for n in app.server.scene._handle_from_node_name
                               if "ball" in n or n.startswith("/gizmos/wam")], 20.0, "the WAM's nodes to go")
            _wait(lambda: name_box.input_value() == "", 20.0, "the name box to follow the session")
            # Saving it as "strokes" asks first; Cancel keeps the WAM session in the file.
            name_box.fill("strokes")
            _wait(lambda: _value(app, "Session name") == "strokes", 10.0, "the name")
            saved = (tmp_path / "strokes.h5").read_bytes()
            page.get_by_role("button", name="Save session").click()
            page.get_by_text("Replace strokes.h5?").first.wait_for(timeout=20_000)
            page.get_by_role("button", name="Cancel").click()
            page.get_by_text("Replace strokes.h5?").first.wait_for(state="hidden", timeout=20_000)
            app.wait_idle()
            assert (tmp_path / "strokes.h5").read_bytes() == saved
            assert load_session(tmp_path / "strokes.h5").robot == "wam"

            # Open the WAM session from the list: the WAM, its demonstration and its name.
            _choose(page, "Saved sessions", "strokes")
            page.get_by_role("button", name="Open session").click()
            _wait(lambda: app.robot == "wam" and [d.uid for d in app.session.demonstrations] == [demo.uid],
                  30.0, "the opened session")
            _wait(lambda: name_box.input_value() == "strokes", 20.0, "the opened session's name")
        finally:
            browser.close()
    assert not errors, f"page errors: {errors}"


def _value(app, label: str):
    """The server's value of the GUI input labelled ``label``."""
    for panel in app.panels:
        for widget in vars(panel).values():
            if getattr(widget, "label", None) == label and hasattr(widget, "value"):
                return widget.value
    return None
