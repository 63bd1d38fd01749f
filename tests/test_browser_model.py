"""The model view and a reproduction in a real browser (Debian chromium + playwright).

Saves the README screenshot static/screenshot_model.png (ellipsoids, a reproduction, the
state graph) when it is missing, or always with TEACH_APP_UPDATE_SCREENSHOT=1.
"""

from __future__ import annotations

import io
import shutil
import time

import numpy as np
import pytest

from teach_app.resources import STATIC_DIR
from teach_app.testing import running_app
from test_browser import CHROMIUM, FLAGS, UPDATE_SCREENSHOT, _wait, close_toasts

SCREENSHOT = STATIC_DIR / "screenshot_model.png"

pytestmark = [pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt-get install -y chromium)")]


def test_the_page_shows_the_model_the_state_graph_and_a_reproduction(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    Image = pytest.importorskip("PIL.Image", reason="Pillow is needed to look at the screenshot")
    with running_app(robot="wam", sessions_dir=tmp_path) as app, sync_api.sync_playwright() as pw:
        assert app.modeling.wait(60.0)  # the example session is fitted on its own
        k = app.modeling.results["ball"].n_states
        i = app.reproducing.reproduce(play=False)
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            errors = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(app.url)
            _wait(lambda: len(app.server.get_clients()) == 1, 30.0, "the page to connect")
            canvas = page.locator("canvas:not([width=\"0\"])").first  # (a 0x0 probe canvas may come first)
            canvas.wait_for(state="visible", timeout=20_000)
            graph = page.locator("svg.state-graph")
            graph.wait_for(timeout=20_000)
            assert page.locator("svg.state-graph circle.state").count() == k
            # Collapse the teaching folders so the model panel is in view, as a user would.
            for title in ("Demonstrations", "Session"):
                page.get_by_text(title, exact=True).first.click()
            graph.scroll_into_view_if_needed()
            client = next(iter(app.server.get_clients().values()))
            item = app.reproducing.items[i]
            centre = 0.5 * (item.positions.min(0) + item.positions.max(0))
            client.camera.position = centre + np.array([0.5, -0.65, 0.35])  # first: look_at moves with it
            client.camera.look_at = centre
            time.sleep(2.0)  # let SwiftShader draw a few frames
            shot = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("RGB"), dtype=float)
            assert shot.std(axis=(0, 1)).max() > 10.0, "the 3D canvas is blank"
            box = graph.bounding_box()
            assert box is not None and box["width"] > 100 and box["height"] > 100
            close_toasts(page, sync_api)  # the README screenshot shows the scene, not the toasts
            time.sleep(0.5)
            page.screenshot(path=str(tmp_path / SCREENSHOT.name))
            if UPDATE_SCREENSHOT or not SCREENSHOT.is_file():
                STATIC_DIR.mkdir(exist_ok=True)
                shutil.copyfile(tmp_path / SCREENSHOT.name, SCREENSHOT)
        finally:
            browser.close()
    assert not errors, f"console errors: {errors}"
