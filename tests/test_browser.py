"""The teaching page in a real browser: Debian's chromium driven by playwright.

Skipped (with the reason) when chromium or playwright is missing; `.ci/run` installs chromium.
Saves the README screenshot to static/screenshot_teaching.png when it is missing, or always
with TEACH_APP_UPDATE_SCREENSHOT=1 (otherwise only into the test's temporary folder).
"""

from __future__ import annotations

import io
import os
import shutil
import time
from urllib.parse import urlparse

import numpy as np
import pytest

from teach_app.resources import STATIC_DIR
from teach_app.testing import running_app
from teach_app.testing.browser import CHROMIUM, FLAGS, drag_along

SCREENSHOT = STATIC_DIR / "screenshot_teaching.png"
UPDATE_SCREENSHOT = os.environ.get("TEACH_APP_UPDATE_SCREENSHOT") == "1"

pytestmark = [pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt-get install -y chromium)")]


def close_toasts(page, sync_api) -> None:
    """Close every notification toast. Closing one re-indexes the rest, so always close the
    first one left (a toast may also close by itself between ``count()`` and ``click()``)."""
    toasts = page.locator(".mantine-Notification-root button")
    for _ in range(10):
        if toasts.count() == 0:
            return
        try:
            toasts.first.click(timeout=2000)
        except sync_api.TimeoutError:
            pass


def _wait(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_page_loads_renders_and_a_mouse_drag_records_a_demonstration(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    Image = pytest.importorskip("PIL.Image", reason="Pillow is needed to look at the screenshot")
    with running_app(robot="wam", sessions_dir=tmp_path) as app, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            errors, requests = [], []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(app.url)
            _wait(lambda: len(app.server.get_clients()) == 1, 30.0, "the page to connect")
            canvas = page.locator("canvas:not([width=\"0\"])").first  # (a 0x0 probe canvas may come first)
            canvas.wait_for(state="visible", timeout=20_000)
            page.get_by_text("Record drags").first.wait_for(timeout=20_000)
            time.sleep(1.5)  # let SwiftShader draw a few frames

            shot = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("RGB"), dtype=float)
            assert shot.std(axis=(0, 1)).max() > 10.0, "the 3D canvas is blank"
            assert len(np.unique(shot.reshape(-1, 3)[::7], axis=0)) > 50

            n_demos = len(app.session.demonstrations)
            client = next(iter(app.server.get_clients().values()))
            box = canvas.bounding_box()
            gizmo = app.scene.effector_gizmos["racket"]
            R = np.array(app.reached["racket"])[:3, :3]
            origin = np.asarray(gizmo.position)
            recorded = False
            for axis in (1, 2, 0):  # grab an arrow of the gizmo, move along it on screen
                drag_along(page, client.camera, box, origin, gizmo.scale * R[:, axis],
                           grab=0.65, tip=1.2, pixels=12.0, moves=6)
                try:
                    _wait(lambda: len(app.session.demonstrations) > n_demos, 5.0, "a recorded demonstration")
                    recorded = True
                    break
                except AssertionError:
                    continue
            assert recorded, f"no mouse drag of the gizmo recorded a demonstration; status: {app.status}"
            demo = app.session.demonstrations[-1]
            assert demo.source == "drag" and demo.n_samples > 20
            assert np.allclose(np.diff(demo.t), 0.01, atol=1e-9)
            time.sleep(0.8)  # the "Recorded" toast arrives after the demonstration
            close_toasts(page, sync_api)  # the README screenshot shows the scene, not the toasts
            time.sleep(0.5)
            page.screenshot(path=str(tmp_path / SCREENSHOT.name))
            if UPDATE_SCREENSHOT or not SCREENSHOT.is_file():  # don't rewrite a tracked file each run
                STATIC_DIR.mkdir(exist_ok=True)
                shutil.copyfile(tmp_path / SCREENSHOT.name, SCREENSHOT)
        finally:
            browser.close()
    assert not errors, f"console errors: {errors}"
    outside = [u for u in requests if urlparse(u).scheme not in ("data", "blob")
               and urlparse(u).hostname != "127.0.0.1"]
    assert not outside, f"requests outside 127.0.0.1: {outside}"
    assert any(urlparse(u).hostname == "127.0.0.1" for u in requests)
