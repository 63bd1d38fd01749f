"""Our own small SVG charts (no plotting dependency), for the experiments' figures and the
teaching page's model panel: panels of lines, points and Gaussian ellipses, and the state
graph of the paper's Fig. 5.

    panel = Panel("BIC", xlabel="K", ylabel="BIC")
    panel.line(ks, bics, label="BIC")
    write(path, figure([panel]))          # a figure file
    html = panel.svg("chart")             # an inline chart for the page

Every function returns SVG text; :func:`figure` makes a standalone document (valid XML).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from teach_app.model.analysis import MIN_EXIT, exit_probabilities

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
FONT = 'font-family="sans-serif"'


def _num(v: float) -> str:
    return f"{v:.2f}"


def _ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values inside [lo, hi]."""
    span = hi - lo
    step = 10 ** np.floor(np.log10(span / n))
    for m in (1, 2, 5, 10):
        if span / (m * step) <= n:
            step *= m
            break
    return np.arange(np.ceil(lo / step), np.floor(hi / step) + 1) * step


@dataclass
class Panel:
    """One plot: data coordinates mapped to a ``width x height`` pixel box with axes and ticks.
    ``equal``: the same scale on both axes (for trajectories and poles); ``margins``: left,
    right, top and bottom of the box, px."""

    title: str = ""
    xlabel: str = ""
    ylabel: str = ""
    width: int = 420
    height: int = 320
    equal: bool = False
    margins: tuple[int, int, int, int] = (58, 12, 28, 42)
    items: list = field(default_factory=list)
    legend: list = field(default_factory=list)

    def line(self, x, y, color: str = PALETTE[0], width: float = 1.5, dash: str | None = None,
             label: str | None = None, opacity: float = 1.0) -> None:
        self.items.append(("line", np.asarray(x, float), np.asarray(y, float), color, width, dash, opacity))
        self._label(label, color, "line")

    def points(self, x, y, color: str = PALETTE[0], size: float = 3.0, marker: str = "circle",
               label: str | None = None) -> None:
        """Markers: "circle", "cross" (an x) or "square"."""
        self.items.append(("points", np.atleast_1d(np.asarray(x, float)), np.atleast_1d(np.asarray(y, float)),
                           color, size, marker, 1.0))
        self._label(label, color, marker)

    def ellipse(self, mean, cov, color: str = PALETTE[0], n_std: float = 1.0, label: str | None = None) -> None:
        """The ``n_std`` contour of a 2-D Gaussian ``mean (2,)``, ``cov (2, 2)``."""
        vals, vecs = np.linalg.eigh(np.asarray(cov, float))
        a = np.linspace(0, 2 * np.pi, 49)
        pts = np.asarray(mean, float)[:, None] + n_std * vecs @ (np.sqrt(np.maximum(vals, 0))[:, None]
                                                                   * np.stack([np.cos(a), np.sin(a)]))
        self.items.append(("area", pts[0], pts[1], color, 1.0, None, 0.25))
        self._label(label, color, "square")

    def hline(self, y: float, color: str = "#888888", dash: str = "4 3") -> None:
        self.items.append(("hline", np.array([]), np.array([y], float), color, 1.0, dash, 1.0))

    def vline(self, x: float, color: str = "#888888", dash: str = "4 3") -> None:
        self.items.append(("vline", np.array([x], float), np.array([]), color, 1.0, dash, 1.0))

    def _label(self, label: str | None, color: str, kind: str) -> None:
        if label and label not in [entry[0] for entry in self.legend]:
            self.legend.append((label, color, kind))

    def _limits(self) -> tuple[float, float, float, float]:
        xs = np.concatenate([it[1] for it in self.items if len(it[1])] or [np.zeros(1)])
        ys = np.concatenate([it[2] for it in self.items if len(it[2])] or [np.zeros(1)])
        xs, ys = xs[np.isfinite(xs)], ys[np.isfinite(ys)]
        x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
        if x1 - x0 < 1e-12:
            x0, x1 = x0 - 1, x1 + 1
        if y1 - y0 < 1e-12:
            y0, y1 = y0 - 1, y1 + 1
        px, py = 0.05 * (x1 - x0), 0.05 * (y1 - y0)
        return x0 - px, x1 + px, y0 - py, y1 + py

    def render(self, ox: float = 0.0, oy: float = 0.0) -> str:
        """The panel as an SVG group at pixel offset (ox, oy)."""
        left, right, top, bottom = self.margins
        w, h = self.width - left - right, self.height - top - bottom
        x0, x1, y0, y1 = self._limits()
        if self.equal:  # grow the tighter axis so one data unit is as long on both
            scale = max((x1 - x0) / w, (y1 - y0) / h)
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            x0, x1, y0, y1 = cx - 0.5 * scale * w, cx + 0.5 * scale * w, cy - 0.5 * scale * h, cy + 0.5 * scale * h

        def px(v):
            return left + (np.asarray(v) - x0) / (x1 - x0) * w

        def py(v):
            return top + (y1 - np.asarray(v)) / (y1 - y0) * h

        out = [f'<g transform="translate({_num(ox)},{_num(oy)})">',
               f'<rect x="{left}" y="{top}" width="{w}" height="{h}" fill="white" stroke="#333"/>',
               f'<text x="{left + w / 2:.1f}" y="18" text-anchor="middle" font-size="13" {FONT}>{escape(self.title)}</text>']
        for t in _ticks(x0, x1):
            out.append(f'<line x1="{_num(px(t))}" y1="{top + h}" x2="{_num(px(t))}" y2="{top + h + 4}" stroke="#333"/>'
                       f'<text x="{_num(px(t))}" y="{top + h + 15}" text-anchor="middle" font-size="10" {FONT}>{t:g}</text>')
        for t in _ticks(y0, y1):
            out.append(f'<line x1="{left - 4}" y1="{_num(py(t))}" x2="{left}" y2="{_num(py(t))}" stroke="#333"/>'
                       f'<text x="{left - 6}" y="{_num(py(t) + 3)}" text-anchor="end" font-size="10" {FONT}>{t:g}</text>')
        out.append(f'<text x="{left + w / 2:.1f}" y="{self.height - 8}" text-anchor="middle" font-size="11" {FONT}>'
                   f'{escape(self.xlabel)}</text>')
        out.append(f'<text x="14" y="{top + h / 2:.1f}" text-anchor="middle" font-size="11" {FONT} '
                   f'transform="rotate(-90 14 {top + h / 2:.1f})">{escape(self.ylabel)}</text>')
        out.append(f'<svg x="{left}" y="{top}" width="{w}" height="{h}" viewBox="{left} {top} {w} {h}">')
        for kind, x, y, color, width, style, opacity in self.items:
            out.append(self._item(kind, px(x) if len(x) else x, py(y) if len(y) else y, color, width, style,
                                  opacity, (left, top, w, h)))
        out.append("</svg>")
        if not self.items:
            out.append(f'<text x="{left + w / 2:.1f}" y="{top + h / 2:.1f}" text-anchor="middle" font-size="11" '
                       f'fill="#999" {FONT}>no data</text>')
        for i, (label, color, kind) in enumerate(self.legend):
            ly = top + 12 + 14 * i
            mark = (f'<line x1="{left + 8}" y1="{ly - 4}" x2="{left + 24}" y2="{ly - 4}" stroke="{color}" stroke-width="2"/>'
                    if kind == "line" else f'<rect x="{left + 11}" y="{ly - 8}" width="8" height="8" fill="{color}"/>')
            out.append(mark + f'<text x="{left + 28}" y="{ly}" font-size="10" {FONT}>{escape(label)}</text>')
        out.append("</g>")
        return "\n".join(out)

    def svg(self, css_class: str, **data: object) -> str:
        """The panel as an inline ``<svg class=css_class data-<key>=value...>`` that fills its
        container's width (e.g. for ``gui.add_html``)."""
        return _inline(self.width, self.height, self.render(), css_class, data)

    @staticmethod
    def _item(kind, x, y, color, width, style, opacity, box) -> str:
        left, top, w, h = box
        if kind in ("line", "area"):
            pts = " ".join(f"{_num(a)},{_num(b)}" for a, b in zip(x, y) if np.isfinite(a) and np.isfinite(b))
            if kind == "area":
                return f'<polygon points="{pts}" fill="{color}" fill-opacity="{opacity}" stroke="{color}"/>'
            dash = f' stroke-dasharray="{style}"' if style else ""
            return (f'<polyline points="{pts}" fill="none" stroke="{color}" stroke-width="{width}"'
                    f' stroke-opacity="{opacity}"{dash}/>')
        if kind == "hline":
            return f'<line x1="{left}" y1="{_num(y[0])}" x2="{left + w}" y2="{_num(y[0])}" stroke="{color}" stroke-dasharray="{style}"/>'
        if kind == "vline":
            return f'<line x1="{_num(x[0])}" y1="{top}" x2="{_num(x[0])}" y2="{top + h}" stroke="{color}" stroke-dasharray="{style}"/>'
        marks = []
        for a, b in zip(x, y):
            if style == "cross":
                marks.append(f'<path d="M{_num(a - width)},{_num(b - width)}L{_num(a + width)},{_num(b + width)}'
                             f'M{_num(a - width)},{_num(b + width)}L{_num(a + width)},{_num(b - width)}" stroke="{color}" stroke-width="1.5"/>')
            elif style == "square":
                marks.append(f'<rect x="{_num(a - width)}" y="{_num(b - width)}" width="{_num(2 * width)}" '
                             f'height="{_num(2 * width)}" fill="{color}"/>')
            else:
                marks.append(f'<circle cx="{_num(a)}" cy="{_num(b)}" r="{_num(width)}" fill="{color}" fill-opacity="0.8"/>')
        return "".join(marks)


def figure(panels: list, columns: int = 2, title: str = "") -> str:
    """A standalone SVG document of ``panels`` (:class:`Panel` or ``(width, height, svg_group)``)
    on a grid."""
    columns = max(1, min(columns, len(panels)))
    sizes = [(p.width, p.height) if isinstance(p, Panel) else p[:2] for p in panels]
    cw, ch = max(s[0] for s in sizes), max(s[1] for s in sizes)
    rows = -(-len(panels) // columns)
    head = 26 if title else 0
    width, height = cw * columns, ch * rows + head
    body = [f'<text x="{width / 2:.0f}" y="18" text-anchor="middle" font-size="15" {FONT}>{escape(title)}</text>'] if title else []
    for i, p in enumerate(panels):
        ox, oy = cw * (i % columns), head + ch * (i // columns)
        body.append(p.render(ox, oy) if isinstance(p, Panel) else f'<g transform="translate({ox},{oy})">{p[2]}</g>')
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}">\n' + "\n".join(body) + "\n</svg>\n")


def line_chart_svg(x, y, *, title: str, xlabel: str, mark: float | None = None, width: int = 260,
                   height: int = 140, missing: dict[int, str] | None = None) -> str:
    """A small inline chart of ``y`` over ``x`` (the page's BIC and EM curves): non-finite
    points left out, ``mark`` a dot at that x (e.g. the chosen K); ``data-points`` is ``len(x)``.
    ``missing`` maps x values that have no y (a K whose fit failed) to why: each is a red cross
    on the axis (``<g class="missing" data-x=..>``) with the reason as its tooltip;
    ``data-missing`` is their number."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    missing = {int(k): str(why) for k, why in (missing or {}).items()}
    panel = Panel(title, xlabel, width=width, height=height, margins=(46, 8, 22, 34))
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.any():
        panel.line(x[ok], y[ok], PALETTE[0])
        if mark is not None and np.any(x[ok] == mark):
            panel.points([mark], [y[ok][x[ok] == mark][0]], "#e8590c", 3.5)
        if missing:  # on the lowest value, so they widen the x range but not the y range
            panel.points(list(missing), [float(y[ok].min())] * len(missing), "#c92a2a", 3.0, "cross")
    body = panel.render()
    if missing and ok.any():
        tips = "".join(f'<g class="missing" data-x="{k}"><title>{escape(f"{k}: {why}")}</title></g>'
                       for k, why in sorted(missing.items()))
        body += tips
    return _inline(panel.width, panel.height, body, "chart", {"points": len(x), "missing": len(missing)})


def to_hex(color: str | tuple[int, ...]) -> str:
    """``"#rrggbb"`` of an RGB (0-255) tuple (a string is returned as it is)."""
    return color if isinstance(color, str) else "#" + "".join(f"{int(c):02x}" for c in color[:3])


def state_graph(priors: np.ndarray, trans: np.ndarray, groups: list[str] | None = None, *,
                colors: list | None = None, active: int | None = None, threshold: float = MIN_EXIT,
                size: int = 420, title: str = "", dt: float | None = None) -> tuple[int, int, str]:
    """The paper's Fig. 5: states on a circle, numbered from 1, with ``a_ii`` inside; an arrow
    ``i -> j`` (``class="transition"``, ``data-from``, ``data-to``) when the probability of
    going to ``j`` once ``i`` is left, ``a_ij / (1 - a_ii)``
    (:func:`~teach_app.model.analysis.exit_probabilities`), is above ``threshold``, its width
    by that probability. The paper's rule, ``a_ij > 0.1``, depends on the sampling rate: at
    100 Hz a state lasts tens of steps and every ``a_ij`` along a chain is 0.01-0.05, so it
    drew self-loops only; self-transitions are left out, as in the paper's figure (with ``dt``,
    each state's tooltip gives its mean duration). Initial probabilities ``pi_i > 0.01`` come
    as arrows from outside.

    ``groups`` colours the states (e.g. by the stroke whose demonstrations visit them) with a
    legend; else ``colors`` (one hex or RGB per state). ``active``: the state to fill (during
    playback, the largest forward variable). Each state is one ``<circle class="state">``.
    Returns ``(width, height, svg group)`` for :func:`figure` (:func:`state_graph_svg`: inline).
    """
    priors, trans = np.asarray(priors, dtype=float), np.asarray(trans, dtype=float)
    k = len(priors)
    if trans.shape != (k, k):
        raise ValueError(f"trans must be ({k}, {k}) for {k} priors, got {trans.shape}")
    centre = np.array([size / 2, size / 2 + 14])
    radius = 0.28 * size
    chord = 2 * radius * np.sin(np.pi / k) if k > 1 else size
    node = float(np.clip(0.38 * chord, 8.0, 22.0))
    angle = -np.pi / 2 + 2 * np.pi * np.arange(k) / k  # state 1 at the top, clockwise
    out_dir = np.stack([np.cos(angle), np.sin(angle)], 1)
    pos = centre + radius * out_dir
    names = list(dict.fromkeys(groups)) if groups else []
    if groups:
        color = [PALETTE[names.index(g) % len(PALETTE)] for g in groups]
    else:
        color = [to_hex(c) for c in colors] if colors is not None else [PALETTE[0]] * k
    # Fixed-size heads (userSpaceOnUse): a thick, probable arrow keeps a small head.
    out = ['<defs><marker id="arrow" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="7" markerHeight="7" '
           'markerUnits="userSpaceOnUse" orient="auto-start-reverse"><path d="M0,0L10,5L0,10z" fill="#444"/>'
           '</marker></defs>',
           f'<text x="{centre[0]:.0f}" y="16" text-anchor="middle" font-size="13" {FONT}>{escape(title)}</text>']
    exits = exit_probabilities(trans)
    for i in range(k):
        for j in range(k):
            if i == j or exits[i, j] <= threshold:
                continue
            u = (pos[j] - pos[i]) / np.linalg.norm(pos[j] - pos[i])
            normal = np.array([-u[1], u[0]]) * 4  # two arrows between a pair do not overlap
            p0, p1 = pos[i] + u * node + normal, pos[j] - u * (node + 2) + normal
            out.append(f'<line class="transition" data-from="{i}" data-to="{j}" x1="{_num(p0[0])}" '
                       f'y1="{_num(p0[1])}" x2="{_num(p1[0])}" y2="{_num(p1[1])}" stroke="#444" '
                       f'stroke-width="{_num(0.5 + 3 * exits[i, j])}" marker-end="url(#arrow)"/>')
    for i in range(k):
        if priors[i] > 0.01:
            u = np.array([np.cos(angle[i] + 0.9), np.sin(angle[i] + 0.9)])
            p0, p1 = pos[i] + u * (node + 22), pos[i] + u * (node + 3)
            # The label just beyond the arrow's start, kept inside the picture (a 6-character label fits).
            lx = float(np.clip(p0[0] + 8 * u[0], 20.0, size - 20.0))
            ly = float(np.clip(p0[1] + 8 * u[1] + 4, 12.0, size - 3.0))
            out.append(f'<line class="prior" data-state="{i}" x1="{_num(p0[0])}" y1="{_num(p0[1])}" '
                       f'x2="{_num(p1[0])}" y2="{_num(p1[1])}" stroke="#1c7ed6" '
                       f'stroke-width="{_num(0.5 + 3 * priors[i])}" marker-end="url(#arrow)"/>'
                       f'<text class="prior-label" x="{_num(lx)}" y="{_num(ly)}" text-anchor="middle" '
                       f'font-size="10" fill="#1c7ed6" {FONT}>π={priors[i]:.2f}</text>')
    for i in range(k):
        on = i == active
        stay = float(trans[i, i])
        tip = f"state {i + 1}: stays with probability {stay:.3f} per step"
        if dt is not None and stay < 1.0:
            tip += f", {dt / (1.0 - stay):.2f} s on average"
        out.append(f'<circle class="state{" active" if on else ""}" data-state="{i}" cx="{_num(pos[i][0])}" '
                   f'cy="{_num(pos[i][1])}" r="{_num(node)}" fill="{color[i]}" fill-opacity="{1 if on else 0.25}" '
                   f'stroke="{color[i]}" stroke-width="{4 if on else 2}"><title>{escape(tip)}</title></circle>'
                   f'<text x="{_num(pos[i][0])}" y="{_num(pos[i][1] - 1)}" text-anchor="middle" font-size="11" '
                   f'{FONT}>{i + 1}</text>'
                   f'<text x="{_num(pos[i][0])}" y="{_num(pos[i][1] + 10)}" text-anchor="middle" font-size="8" '
                   f'{FONT}>{stay:.2f}</text>')
    for n, name in enumerate(names):
        out.append(f'<rect x="8" y="{size + 2 + 14 * n}" width="9" height="9" fill="{PALETTE[n % len(PALETTE)]}"/>'
                   f'<text x="22" y="{size + 10 + 14 * n}" font-size="10" {FONT}>{escape(name)}</text>')
    key = f"arrows: a_ij / (1 - a_ii) > {threshold:g}; in each state its a_ii"
    out.append(f'<text x="8" y="{size + 10 + 14 * len(names)}" font-size="10" {FONT}>{escape(key)}</text>')
    return size, size + 30 + 14 * len(names), "\n".join(out)


def state_graph_svg(priors: np.ndarray, trans: np.ndarray, *, size: int = 260, **options) -> str:
    """:func:`state_graph` as an inline ``<svg class="state-graph" data-states="K">`` that fills
    its container's width."""
    width, height, group = state_graph(priors, trans, size=size, **options)
    return _inline(width, height, group, "state-graph", {"states": len(priors)})


def _inline(width: int, height: int, body: str, css_class: str, data: dict) -> str:
    attrs = "".join(f' data-{key}="{escape(str(value))}"' for key, value in data.items())
    return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" width="100%" '
            f'class="{css_class}"{attrs}>{body}</svg>')


def write(path: str | Path, svg: str) -> Path:
    path = Path(path)
    path.write_text(svg, encoding="utf-8")
    return path
