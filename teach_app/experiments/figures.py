"""The experiments' figures (SVG text), from the arrays :func:`strokes.run` and :func:`feeding.run`
return: trajectories, the state graph (Fig. 5), the pole plots (Figs. 1 and 2), Fig. 6."""

from __future__ import annotations

import numpy as np

from teach_app.experiments.feeding_scene import LANDMARKS
from teach_app.experiments.strokes_scene import STROKES
from teach_app.charts import PALETTE, Panel, figure, state_graph
from teach_app.model.selection import LABELS


def _kind_color(kind: str) -> str:
    return PALETTE[[s.name for s in STROKES].index(kind)]


def strokes_trajectories(art: dict) -> str:
    """Demonstrations (solid) and reproductions (dashed) in the ball frame, side and top views."""
    panels = [Panel("side view (ball frame)", "x (m)", "z (m)", equal=True),
              Panel("top view (ball frame)", "x (m)", "y (m)", equal=True)]
    for demo, kind in zip(art["data"].demos, art["kinds"]):
        for panel, axis in zip(panels, (2, 1)):
            panel.line(demo[:, 0], demo[:, axis], _kind_color(kind), label=f"{kind} demonstration")
    ev = art["variants"]["default"]
    for x, kind in zip(ev["x"], ev["start_kinds"]):
        for panel, axis in zip(panels, (2, 1)):
            panel.line(x[:, 0], x[:, axis], _kind_color(kind), 1.2, "5 3", label=f"{kind} reproduction")
            panel.points(x[:1, 0], x[:1, axis], _kind_color(kind), 3)
    for panel in panels:
        panel.points([0.0], [0.0], "#000000", 5, "cross", label="ball")
    return figure(panels, 2, "Strokes: demonstrations and reproductions (racket position)")


def strokes_state_graph(results: dict, art: dict) -> str:
    model = art["model"]
    graph = state_graph(model.priors, model.trans, art["per_state"],
                        title=f"K = {model.n_states} states ({LABELS.get(results.get('criterion', 'bic'), 'BIC')})")
    return figure([graph], 1, "Strokes: the state graph (as the paper's Fig. 5)")


def strokes_bic(results: dict) -> str:
    """The curve of the criterion that chose K (the paper's BIC, or the default criterion)."""
    label = LABELS.get(results.get("criterion", "bic"), "BIC")
    panel = Panel(f"{label} over the number of states", "K", label)
    ks = sorted(int(k) for k in results["bic"])
    panel.line(ks, [results["bic"][str(k)] for k in ks], label=label)
    panel.points(ks, [results["bic"][str(k)] for k in ks])
    panel.vline(results["n_states"])
    return figure([panel], 1)


def strokes_poles(results: dict, art: dict) -> str:
    """Fig. 1 (basic controller: eigenvalues of each state's A_i) and Fig. 2 (extended
    controller at kP_max, kV = 1/dt) in the complex plane, coloured by stroke."""
    basic = Panel("basic controller: poles of dx = A_i x + b_i", "Re (1/s)", "Im (1/s)")
    paper, default = art["variants"]["paper"], art["variants"]["default"]
    ext = Panel(f"paper's extended controller: kP = {paper['kp_max']:.3g}, kV = {paper['kv']:.0f}",
                "Re (1/s)", "Im (1/s)")
    disc = Panel(f"default controller as integrated: kP = {default['kp_max']:.3g}, dt = {art['data'].dt:g} s",
                 "Re", "Im", equal=True)
    a = np.linspace(0, 2 * np.pi, 181)
    disc.line(np.cos(a), np.sin(a), "#888888", 1.0, "4 3", label="unit circle")
    for panel, poles in ((basic, art["basic_poles"]), (ext, art["extended_poles"]), (disc, art["discrete_poles"])):
        for i, kind in enumerate(art["per_state"]):
            panel.points(poles[i].real, poles[i].imag, _kind_color(kind), 3, "cross", label=f"states of {kind}")
        if panel is not disc:
            panel.vline(0.0)
    return figure([basic, ext, disc], 3, "Strokes: per-state poles (as the paper's Figs. 1 and 2)")


def strokes_forward_variable(art: dict) -> str:
    """The forward variable of the first reproduction of each stroke: which chain it follows."""
    ev = art["variants"]["default"]
    panels = []
    for stroke in STROKES:
        if stroke.name not in ev["start_kinds"]:
            continue
        b = ev["start_kinds"].index(stroke.name)
        h = ev["rollout"].h[b]
        panel = Panel(f"reproduction {b + 1} (start near {stroke.name})", "step", "h_i")
        for i, kind in enumerate(art["per_state"]):
            panel.line(np.arange(len(h)), h[:, i], _kind_color(kind), 1.2, label=f"states of {kind}")
        panels.append(panel)
    return figure(panels, 2, "Strokes: forward variable h of the HMM during reproductions")


def feeding_fig6(art: dict) -> str:
    """Fig. 6 analogue: each frame's demonstrations and its states (1-sigma, x-z plane of the
    frame); narrow states near the landmark that matters (the plate early, the mouth late)."""
    panels = []
    for name in LANDMARKS:
        data, model = art["data"][name], art["models"][name]
        panel = Panel(f"{name} frame", "x (m)", "z (m)", equal=True)
        for d in data.demos:
            panel.line(d[:, 0], d[:, 2], "#777777", 1.0, label="demonstrations")
        for i in range(model.n_states):
            panel.ellipse(model.means[i, [0, 2]], model.covs[i][np.ix_([0, 2], [0, 2])],
                          PALETTE[i % len(PALETTE)], label=f"state {i + 1}")
        panel.points([0.0], [0.0], "#000000", 5, "cross", label=name)
        panels.append(panel)
    size = Panel("state size over the motion", "state", "sqrt(det Sigma_x)^(1/3) (cm)")
    for k, name in enumerate(LANDMARKS):
        model = art["models"][name]
        sizes = [100 * np.linalg.det(c[:3, :3]) ** (1 / 6) for c in model.covs]
        size.line(np.arange(1, model.n_states + 1), sizes, PALETTE[k + 2], label=f"{name} frame")
        size.points(np.arange(1, model.n_states + 1), sizes, PALETTE[k + 2])
    panels.append(size)
    return figure(panels, 3, "Feeding: one HMM per landmark frame (as the paper's Fig. 6)")


def feeding_reproductions(results: dict, art: dict) -> str:
    """Top and side views of the reproductions for the new layouts, with the landmarks."""
    rig = art["rig"]
    rep, _ = art["variants"]["default"]
    top = Panel("new layouts, top view", "x (m)", "y (m)", equal=True)
    side = Panel("new layouts, side view", "x (m)", "z (m)", equal=True)
    for i, (layout, path) in enumerate(zip(art["inside"], rep["paths"])):
        color = PALETTE[i % len(PALETTE)]
        poses = layout.poses(rig)
        for panel, axis in ((top, 1), (side, 2)):
            panel.line(path[:, 0], path[:, axis], color, 1.2)
            panel.points([poses["plate"][0, 3]], [poses["plate"][axis, 3]], color, 4, "square")
            panel.points([poses["mouth"][0, 3]], [poses["mouth"][axis, 3]], color, 5, "cross")
    top.legend += [("plate", "#444444", "square"), ("mouth (cross)", "#444444", "square")]
    dist = Panel("distances per layout (target 2 cm)", "layout", "distance (cm)")
    n = len(results["plate_distances"])
    dist.points(np.arange(1, n + 1), 100 * np.array(results["plate_distances"]), PALETTE[0], 4, label="plate at scoop")
    dist.points(np.arange(1, n + 1), 100 * np.array(results["mouth_distances"]), PALETTE[1], 4, "square",
                label="mouth at end")
    offset = n
    for entry in results["outside"].values():
        m = len(entry["plate_distances"])
        xs = np.arange(offset + 1, offset + m + 1)
        dist.points(xs, 100 * np.array(entry["plate_distances"]), PALETTE[0], 4, "cross")
        dist.points(xs, 100 * np.array(entry["mouth_distances"]), PALETTE[1], 4, "cross")
        dist.vline(offset + 0.5)
        offset += m
    dist.hline(100 * results["target"])
    return figure([top, side, dist], 3, "Feeding: reproductions (crosses on the right: outside the range)")
