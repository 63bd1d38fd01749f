"""Small inline-SVG charts and tables for the model panel (no plotting package needed).

:func:`line_chart_svg` draws one curve (the BIC over K, the EM log-likelihood over
iterations); :func:`pole_table_html` shows per-state stability of the basic and extended
controllers. Both return text for ``gui.add_html``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

_W, _H = 260.0, 130.0
_L, _R, _T, _B = 46.0, 8.0, 16.0, 24.0   # margins, px


def _ticks(lo: float, hi: float) -> tuple[float, float]:
    if not np.isfinite(lo) or not np.isfinite(hi) or hi - lo < 1e-12:
        return lo - 1.0, hi + 1.0
    pad = 0.05 * (hi - lo)
    return lo - pad, hi + pad


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.2e}"


def line_chart_svg(x: Sequence[float], y: Sequence[float], *, title: str, xlabel: str,
                   mark: float | None = None, integer_x: bool = False) -> str:
    """An SVG line chart of ``y`` over ``x`` (same length); ``mark`` draws a dot at that x
    (e.g. the chosen K). An empty series gives a chart saying "no data"."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    head = (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {_W:.0f} {_H:.0f}" width="100%" '
            f'class="chart" data-points="{len(x)}">'
            f'<text x="{_W / 2:.0f}" y="11" font-size="10" text-anchor="middle" fill="#333">{title}</text>')
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) == 0:
        return head + f'<text x="{_W / 2:.0f}" y="{_H / 2:.0f}" font-size="10" text-anchor="middle" ' \
                      'fill="#999">no data</text></svg>'
    x0, x1 = (x.min() - 0.5, x.max() + 0.5) if integer_x else _ticks(x.min(), x.max())
    y0, y1 = _ticks(y.min(), y.max())

    def sx(v: np.ndarray | float) -> np.ndarray:
        return _L + (np.asarray(v) - x0) / (x1 - x0) * (_W - _L - _R)

    def sy(v: np.ndarray | float) -> np.ndarray:
        return _H - _B - (np.asarray(v) - y0) / (y1 - y0) * (_H - _T - _B)

    points = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(sx(x), sy(y)))
    parts = [head,
             f'<rect x="{_L}" y="{_T}" width="{_W - _L - _R}" height="{_H - _T - _B}" fill="none" stroke="#ccc"/>',
             f'<polyline points="{points}" fill="none" stroke="#1c7ed6" stroke-width="1.5"/>']
    for v in (y.min(), y.max()):
        parts.append(f'<text x="{_L - 3}" y="{sy(v) + 3:.1f}" font-size="8" text-anchor="end" fill="#555">'
                     f'{_fmt(v)}</text>')
    xt = np.unique(x) if integer_x and len(np.unique(x)) <= 12 else np.array([x.min(), x.max()])
    for v in xt:
        parts.append(f'<text x="{sx(v):.1f}" y="{_H - _B + 10}" font-size="8" text-anchor="middle" fill="#555">'
                     f'{int(v) if integer_x else _fmt(v)}</text>')
    parts.append(f'<text x="{(_L + _W - _R) / 2:.0f}" y="{_H - 3}" font-size="9" text-anchor="middle" '
                 f'fill="#555">{xlabel}</text>')
    if mark is not None and np.any(x == mark):
        parts.append(f'<circle cx="{sx(mark):.1f}" cy="{sy(y[x == mark][0]):.1f}" r="3.5" fill="#e8590c" '
                     'class="mark"/>')
    parts.append("</svg>")
    return "".join(parts)


def pole_table_html(basic: Sequence[dict], extended: Sequence[dict], colors: Sequence[Sequence[int]]) -> str:
    """An HTML table, one row per state: the largest real part of its poles (1/s) and whether
    it is stable, for the basic and the extended controller (rows of
    :func:`teach_app.model.pole_table`)."""
    def cell(row: dict) -> str:
        worst = max(complex(p).real for p in row["poles"])
        mark = "stable" if row["stable"] else "unstable"
        color = "#2b8a3e" if row["stable"] else "#c92a2a"
        return f'<td style="color:{color}" class="{mark}">{mark} ({worst:.3g})</td>'

    rows = []
    for b, e in zip(basic, extended):
        i = b["state"]
        c = "#" + "".join(f"{int(v):02x}" for v in colors[i][:3])
        rows.append(f'<tr><td><span style="color:{c}">&#9679;</span> {i + 1}</td>{cell(b)}{cell(e)}</tr>')
    return ('<table class="poles" style="font-size:0.8em;width:100%"><tr><th>state</th><th>basic</th>'
            '<th>extended</th></tr>' + "".join(rows) + "</table>"
            '<div style="font-size:0.7em;color:#666">largest real part of the poles, 1/s</div>')
