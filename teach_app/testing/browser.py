"""What driving the page in Debian's chromium needs: the executable, its flags, and where a
world point appears on the canvas (to aim ``page.mouse`` at a gizmo)."""

from __future__ import annotations

import shutil
from typing import Any

import numpy as np

#: Debian's chromium (``apt-get install -y chromium``), or None when it is not installed.
CHROMIUM: str | None = shutil.which("chromium")

#: Headless chromium with software WebGL (SwiftShader) and nothing that phones home.
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--enable-unsafe-swiftshader"]


def project(camera: Any, point: np.ndarray, width: float, height: float) -> np.ndarray:
    """Pixel ``(x, y)`` of world ``point`` (m) seen by a viser client camera (vertical ``fov``,
    rad) on a canvas of ``width`` x ``height`` pixels."""
    forward = camera.look_at - camera.position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, camera.up_direction)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rel = point - camera.position
    f = 0.5 * height / np.tan(0.5 * camera.fov)
    z = rel @ forward
    return np.array([0.5 * width + f * (rel @ right) / z, 0.5 * height + f * (rel @ down) / z])


def drag_along(page: Any, camera: Any, box: dict, origin: np.ndarray, direction: np.ndarray, *,
               grab: float, tip: float, pixels: float, moves: int) -> None:
    """Press the mouse at ``origin + grab * direction`` (world, m: ``direction`` a gizmo arrow
    scaled to its length) on the canvas ``box`` (playwright's bounding box) and move it
    ``moves`` times by ``pixels`` towards ``origin + tip * direction`` on screen, then release.
    Each move waits for a frame in software WebGL: keep them few."""
    at = project(camera, origin + grab * direction, box["width"], box["height"])
    to = project(camera, origin + tip * direction, box["width"], box["height"])
    step = (to - at) / max(float(np.linalg.norm(to - at)), 1e-6)
    x0, y0 = box["x"] + at[0], box["y"] + at[1]
    page.mouse.move(x0, y0)
    page.mouse.down()
    for k in range(1, moves + 1):
        page.mouse.move(x0 + pixels * k * step[0], y0 + pixels * k * step[1])
    page.mouse.up()
