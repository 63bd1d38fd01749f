"""The state graph of an HMM as inline SVG, drawn as in the paper's Fig. 5.

States sit on a circle, numbered from 1 and coloured like their ellipsoids; an arrow
``i -> j`` is drawn for every transition ``a_ij`` above :data:`MIN_TRANSITION` (self-transitions
as small loops outside the circle), its width growing with the probability; the initial
probabilities ``pi_i`` are short arrows coming in from outside, labelled with their value.
The active state (during playback: the largest forward variable ``h``) is filled.

Every state is one ``<circle class="state" data-state="i">``, so a test or a script can count
them in the HTML.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Transitions at or below this probability are not drawn (the paper: 0.1).
MIN_TRANSITION = 0.1
#: Initial probabilities below this are not drawn.
MIN_PRIOR = 0.01

_SIZE = 260.0      # SVG width and height, px
_RING = 80.0       # radius of the circle the states sit on
_NODE = 15.0       # radius of a state's disc


def _hex(color: Sequence[int]) -> str:
    return "#" + "".join(f"{int(c):02x}" for c in color[:3])


def _arrow(x0: float, y0: float, x1: float, y1: float, width: float, color: str, bend: float = 0.0) -> str:
    """A (bent) arrow from (x0, y0) to (x1, y1); ``bend`` is the control point's offset, px."""
    mx, my = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    dx, dy = x1 - x0, y1 - y0
    length = max(np.hypot(dx, dy), 1e-9)
    cx, cy = mx - bend * dy / length, my + bend * dx / length
    return (f'<path d="M{x0:.1f},{y0:.1f} Q{cx:.1f},{cy:.1f} {x1:.1f},{y1:.1f}" fill="none" '
            f'stroke="{color}" stroke-width="{width:.2f}" marker-end="url(#arrowhead)"/>')


def state_graph_svg(priors: np.ndarray, trans: np.ndarray, *, colors: Sequence[Sequence[int]] | None = None,
                    active: int | None = None, title: str = "") -> str:
    """The SVG text of the state graph of ``priors (K,)`` and ``trans (K, K)``.

    ``colors``: one RGB (0-255) per state (default grey); ``active``: the state to fill, or None.
    """
    priors = np.asarray(priors, dtype=float)
    trans = np.asarray(trans, dtype=float)
    k = len(priors)
    if trans.shape != (k, k):
        raise ValueError(f"trans must be ({k}, {k}) for {k} priors, got {trans.shape}")
    colors = [_hex(c) for c in colors] if colors is not None else ["#888888"] * k
    centre = _SIZE / 2
    angles = -np.pi / 2 + 2 * np.pi * np.arange(k) / k   # state 1 at the top, clockwise
    ux, uy = np.cos(angles), np.sin(angles)
    px, py = centre + _RING * ux, centre + _RING * uy
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {_SIZE:.0f} {_SIZE:.0f}" width="100%" '
             f'class="state-graph" data-states="{k}">',
             # Fixed-size heads (userSpaceOnUse): a thick, probable arrow keeps a small head.
             '<defs><marker id="arrowhead" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="7" '
             'markerHeight="7" markerUnits="userSpaceOnUse" orient="auto-start-reverse">'
             '<path d="M0,0 L10,5 L0,10 z" fill="#555"/></marker></defs>']
    if title:
        parts.append(f'<text x="4" y="12" font-size="10" fill="#666">{title}</text>')
    for i in range(k):
        for j in range(k):
            a = trans[i, j]
            if a <= MIN_TRANSITION:
                continue
            width = 0.6 + 4.0 * a
            if i == j:  # a loop outside the circle
                ox, oy = px[i] + _NODE * ux[i], py[i] + _NODE * uy[i]
                tx, ty = -uy[i], ux[i]
                s = 0.6 * _NODE
                parts.append(f'<path d="M{ox - s * tx:.1f},{oy - s * ty:.1f} C{ox - s * tx + 2 * s * ux[i]:.1f},'
                             f'{oy - s * ty + 2 * s * uy[i]:.1f} {ox + s * tx + 2 * s * ux[i]:.1f},'
                             f'{oy + s * ty + 2 * s * uy[i]:.1f} {ox + s * tx:.1f},{oy + s * ty:.1f}" fill="none" '
                             f'stroke="#555" stroke-width="{width:.2f}" marker-end="url(#arrowhead)" '
                             f'class="transition" data-from="{i}" data-to="{j}"/>')
                continue
            dx, dy = px[j] - px[i], py[j] - py[i]
            d = np.hypot(dx, dy)
            ex, ey = dx / d, dy / d
            parts.append(_arrow(px[i] + _NODE * ex, py[i] + _NODE * ey, px[j] - _NODE * ex, py[j] - _NODE * ey,
                                width, "#555", bend=12.0 if trans[j, i] > MIN_TRANSITION else 0.0)
                         .replace("<path ", f'<path class="transition" data-from="{i}" data-to="{j}" ', 1))
    for i in range(k):
        if priors[i] >= MIN_PRIOR:  # the initial probability: an arrow in from outside
            # Beside the self-loop (rotated a little), so the two do not overlap.
            rot = angles[i] + 0.45
            rx, ry = np.cos(rot), np.sin(rot)
            x0, y0 = centre + (_RING + 52) * rx, centre + (_RING + 52) * ry
            x1, y1 = px[i] + (_NODE + 2) * np.cos(rot + 0.3), py[i] + (_NODE + 2) * np.sin(rot + 0.3)
            parts.append(_arrow(x0, y0, x1, y1, 0.6 + 3.0 * priors[i], "#1c7ed6")
                         .replace("<path ", f'<path class="prior" data-state="{i}" ', 1))
            parts.append(f'<text x="{x0:.1f}" y="{y0:.1f}" font-size="9" fill="#1c7ed6" text-anchor="middle">'
                         f'{priors[i]:.2f}</text>')
    for i in range(k):
        on = i == active
        parts.append(f'<circle class="state{" active" if on else ""}" data-state="{i}" cx="{px[i]:.1f}" '
                     f'cy="{py[i]:.1f}" r="{_NODE:.0f}" fill="{colors[i] if on else "#ffffff"}" '
                     f'stroke="{colors[i]}" stroke-width="{4 if on else 2.5}"/>')
        parts.append(f'<text x="{px[i]:.1f}" y="{py[i] + 4:.1f}" font-size="12" text-anchor="middle" '
                     f'fill="{"#ffffff" if on else "#222"}">{i + 1}</text>')
    parts.append("</svg>")
    return "".join(parts)
