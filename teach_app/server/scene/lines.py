"""Lines in the scene: ``/demos/<i>`` (one per demonstration), ``/reproductions/<i>`` and
``/dmp/<i>`` (a reproduction and the DMP drawn beside it)."""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from typing import Any

import numpy as np
import viser

from teach_app.server.scene.rig import RigScene

#: Colours of the reproductions, in turn.
REPRODUCTION_COLORS = ((230, 73, 128), (250, 176, 5), (18, 184, 134), (121, 80, 242), (253, 126, 20), (34, 139, 230))
DMP_COLOR = (120, 120, 120)


#: Demonstration hues keep this far (in hue, 0..1) from red, the colour of "Delete".
RED_MARGIN = 0.1


def demo_color(i: int) -> tuple[int, int, int]:
    """A distinct RGB colour for demonstration ``i`` (golden-ratio hues), never a red: hues
    within :data:`RED_MARGIN` of red are left out, so a "Replay" button in the demonstration's
    colour cannot be taken for "Delete"."""
    hue = RED_MARGIN + (1.0 - 2 * RED_MARGIN) * ((0.08 + 0.618034 * i) % 1.0)
    r, g, b = colorsys.hsv_to_rgb(hue, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def _segments(points: np.ndarray) -> np.ndarray:
    """``(N - 1, 2, 3)`` float32 segments of a polyline ``points (N, 3)``."""
    return np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)


def draw_demonstrations(server: viser.ViserServer, scene: RigScene, demonstrations: Sequence[Any]) -> None:
    """One ``/demos/<i>`` line per demonstration (all its effectors), in its own colour; disabled dimmed."""
    for line in scene.demo_lines:
        line.remove()
    scene.demo_lines.clear()
    for i, demo in enumerate(demonstrations):
        segments = [_segments(p[:, :3]) for p in demo.poses.values() if len(p) > 1]
        if not segments:
            continue
        color = demo_color(i) if demo.enabled else (150, 150, 150)
        scene.demo_lines.append(server.scene.add_line_segments(
            f"/demos/{i}", points=np.concatenate(segments), colors=color, thickness=0.004))


class ReproductionLines:
    """The ``/reproductions/<i>`` (and ``/dmp/<i>``) lines; a line drawn again replaces the old one."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._server = server
        self._lines: dict[str, Any] = {}  # node name -> its handle

    def draw(self, i: int, positions: np.ndarray, dmp: np.ndarray | None = None) -> None:
        """Reproduction ``i`` through ``positions (T, 3)`` (world, m), and its DMP ``(T, 3)`` if given."""
        self._add(f"/reproductions/{i}", positions, REPRODUCTION_COLORS[i % len(REPRODUCTION_COLORS)], 0.006)
        if dmp is not None:
            self._add(f"/dmp/{i}", dmp, DMP_COLOR, 0.004)

    def clear(self) -> None:
        for line in self._lines.values():
            line.remove()
        self._lines.clear()

    def _add(self, name: str, points: np.ndarray, color: tuple[int, int, int], thickness: float) -> None:
        self._lines[name] = self._server.scene.add_line_segments(name, points=_segments(points), colors=color,
                                                                 thickness=thickness)
