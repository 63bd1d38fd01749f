"""The "Model" panel: how K is chosen, fit progress, and for one frame the curve of the
criterion that chose K, the EM log-likelihood curve, the state graph (paper Fig. 5) and the
per-state pole table.

Callbacks only set a value on :class:`~teach_app.server.modeling.Modeling` (which submits to
the background learner); drawing happens on the modeling worker's thread.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import viser

from teach_app.charts import line_chart_svg, state_graph_svg, to_hex
from teach_app.model import CANDIDATES, Reproducer, pole_table
from teach_app.model.selection import LABELS
from teach_app.session.fusion import FUSIONS, TP_HMM
from teach_app.session.model_settings import TP_DEFAULT_K
from teach_app.server.events import ModelEvent
from teach_app.server.guards import markdown_text
from teach_app.server.scene import state_color

if TYPE_CHECKING:
    from teach_app.learning import FitResult
    from teach_app.server.app import TeachingServer


def missing_candidates(r: FitResult) -> dict[int, str]:
    """The candidate K of ``r``'s search that have no BIC, and why (the fit failed: its error;
    K fixed: no search)."""
    if r.settings.get("chosen_by") in (None, "fixed"):
        return {}
    failed = {int(k): str(why) for k, why in (r.settings.get("failed") or {}).items()}
    stops = r.settings.get("criterion") == "reproduction"  # the search stops at the first K that reproduces
    out = {}
    for k in r.settings.get("candidates") or []:
        k = int(k)
        if k in r.bic:
            continue
        if k in failed:
            out[k] = f"the fit failed: {failed[k]}"
        elif not (stops and k > r.n_states):  # beyond the chosen K: not needed, not missing
            out[k] = "not fitted"
    return out


def tp_k_note(r: FitResult) -> str:
    """Why a task-parameterized model with its default K shows no curve over K."""
    return (f"K = {r.n_states}: the task-parameterized default, not chosen by a criterion, so there is no curve. "
            "Measured over moved landmarks (docs/landmarks.md): K = 10 reached via and end landmarks within 2 cm "
            "in every layout inside the demonstrated range and 96.8 % at 1.5 times it; BIC picks 12 there, "
            "which is no better, once ran to the region's edge at 2 times, and costs 3.5 times the fit. "
            "Turn off 'Choose states by BIC' to fix K yourself.")


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


class ModelPanel:
    def __init__(self, app: TeachingServer) -> None:
        self.modeling = modeling = app.modeling
        gui = app.server.gui
        with gui.add_folder("Model", order=3):
            # The label is the public contract's (scripts and checks set it by name); the criterion
            # is the reproduction one by default, and the hint says so.
            self.by_bic = gui.add_checkbox("Choose states by BIC", modeling.by_bic,
                                           hint="Choose K (1 to 12) by the selection criterion: by default the "
                                                "smallest K whose model reproduces every demonstration from its "
                                                "start to rest at its end (teach-app fit --criterion bic: the paper's BIC).")
            self.states = gui.add_slider("States", min=1, max=max(CANDIDATES), step=1,
                                         initial_value=modeling.n_states, disabled=modeling.by_bic,
                                         hint="K when 'Choose states by BIC' is off.")
            self.fusion = gui.add_dropdown("Landmark frames", FUSIONS, initial_value=modeling.fusion,
                                           hint="tp-hmm (default): one task-parameterized HMM whose states are seen "
                                                "from every landmark, K = 10 unless fixed, reproduced by LQR tracking "
                                                "inside the demonstrated region (it generalises to moved landmarks: "
                                                "docs/landmarks.md). per-frame: the paper's one HMM per landmark frame.")
            self.orientation = gui.add_checkbox("Learn orientation", modeling.orientation,
                                                hint="Also learn the hand's orientation (e.g. the racket's face).")
            self.fit = gui.add_button("Fit model", hint="Fit again now (fits also run by themselves).")
            self.bar = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.status = gui.add_markdown(modeling.message)
            self.frame = gui.add_dropdown("Model frame", ("-",), initial_value="-",
                                          hint="The frame whose curves, graph and poles are shown.")
            self.graph = gui.add_html("")
            self.bic = gui.add_html("")
            self.loglik = gui.add_html("")
            self.poles = gui.add_html("")
        self.by_bic.on_update(self._on_by_bic)
        self.states.on_update(self._on_states)
        self.orientation.on_update(
            lambda e: e.client is not None and modeling.set_k(orientation=bool(self.orientation.value)))
        self.fusion.on_update(lambda e: e.client is not None and modeling.set_k(fusion=str(self.fusion.value)))
        self.fit.on_click(lambda e: modeling.fit(force=True))
        self.frame.on_update(lambda e: e.client is not None and self._draw_frame())
        modeling.on_update(self._on_modeling)

    # -- callbacks (tiny) ------------------------------------------------------------------
    def _on_by_bic(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        self.states.disabled = self.by_bic.value
        self.modeling.set_k(by_bic=self.by_bic.value)

    def _on_states(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.modeling.set_k(n_states=int(self.states.value))

    # -- drawing (modeling worker / learner threads) ---------------------------------------
    def _on_modeling(self, event: ModelEvent) -> None:
        if event is ModelEvent.PROGRESS:
            self._draw_progress()
        elif event is ModelEvent.MODEL:
            self._draw_progress()
            self.status.content = self.modeling.message
            frames = tuple(self.modeling.results) or ("-",)
            if tuple(self.frame.options) != frames:
                self.frame.options = frames
            if self.frame.value not in frames:
                self.frame.value = frames[0]
            self._draw_frame()
        elif event is ModelEvent.SETTINGS:
            self._show_settings()
        elif event is ModelEvent.HIGHLIGHT:
            self._draw_graph(self._result())
        elif event is ModelEvent.LAYOUT:  # a TP-HMM's fused states moved with the landmarks
            r = self._result()
            self.poles.content = "" if r is None else self._pole_html(r)

    def _show_settings(self) -> None:
        """The settings the shown model was made with (adopted from an opened session, or the
        robot's defaults) and, in the "States" slider, the K in use."""
        m = self.modeling
        for widget, value in ((self.by_bic, m.by_bic), (self.states, m.n_states), (self.orientation, m.orientation),
                              (self.fusion, m.fusion)):
            if widget.value != value:
                widget.value = value
        self.states.disabled = m.by_bic

    def _draw_progress(self) -> None:
        info = self.modeling.progress
        if info is None:
            self.bar.visible = False
            return
        self.bar.visible = True
        self.bar.value = float(100.0 * info.get("fraction", 0.0))
        if "K" in info:
            what = "choosing K" if info.get("phase") == "bic" else "fitting"
            self.status.content = (f"Learning in frame **{markdown_text(str(info.get('frame')))}**: {what}, K = {info['K']}, "
                                   f"EM iteration {info.get('iteration', 0)}")

    def _result(self) -> FitResult | None:
        r = self.modeling.results.get(self.frame.value)
        return r if r is not None and r.ok else None

    def _draw_frame(self) -> None:
        r = self._result()
        self._draw_graph(r)
        if r is None:
            for html in (self.bic, self.loglik, self.poles):
                html.content = ""
            return
        ll = r.log_likelihoods
        self.loglik.content = line_chart_svg(np.arange(1, len(ll) + 1), ll, title="EM log-likelihood",
                                             xlabel="iteration")
        self.poles.content = self._pole_html(r)
        if r.settings.get("chosen_by") == TP_DEFAULT_K:  # K was not chosen by a criterion: no curve to show
            self.bic.content = f'<div class="missing-k" style="font-size:0.75em;color:#666">{_escape(tp_k_note(r))}</div>'
            return
        ks = sorted(r.bic)  # the curve of the criterion that chose K (or the BIC of a fixed K)
        label = LABELS.get(r.settings.get("criterion", "bic"), "BIC")
        missing = missing_candidates(r)
        chosen = r.settings.get("chosen_by") not in (None, "fixed")
        how = f"by {label}" if chosen else "fixed"
        self.bic.content = line_chart_svg(ks, [r.bic[k] for k in ks],
                                          title=f"{label} over K (K = {r.n_states} in use, {how})",
                                          xlabel="K", mark=r.n_states, missing=missing) + (
            "".join(f'<div class="missing-k" style="font-size:0.75em;color:#c92a2a">K = {k}: {_escape(why)}</div>'
                    for k, why in sorted(missing.items())) or (
                '<div class="missing-k" style="font-size:0.75em;color:#666">K fixed: no other K was fitted (turn on '
                "'Choose states by BIC' to compare them).</div>" if not chosen else ""))

    def _draw_graph(self, r: FitResult | None) -> None:
        if r is None:
            self.graph.content = ""
            return
        frames = list(self.modeling.models())
        active = self.modeling.active_state if frames and frames[0] == r.frame else None
        # A TP-HMM's frames share one chain of states: its graph is the same from every frame.
        title = (f"states of the task-parameterized model ({' + '.join(r.settings['frames'])})"
                 if r.settings.get("fusion") == TP_HMM else f"states in frame {r.frame}")
        self.graph.content = state_graph_svg(r.priors, r.trans, colors=[state_color(i) for i in range(r.n_states)],
                                             active=active, title=title, dt=r.settings.get("dt"))

    def _pole_html(self, r: FitResult) -> str:
        pos, vel, dt = r.settings["pos_dims"], r.settings["vel_dims"], float(r.settings["dt"])
        try:
            # The extended column is the controller the app reproduces with (the defaults), at
            # its full position gain: the adaptive gain reaches it off the demonstrations and
            # is near 0 on them, where the controller follows the basic field. A TP-HMM's
            # states are those fused for the landmarks where they are now.
            model = self.modeling.fused() if r.settings.get("fusion") == TP_HMM else r.model()
            rep = Reproducer(model, pos_dims=pos, vel_dims=vel, dt=dt, controller="extended")
            basic = pole_table(model.means, model.covs, pos, vel, system="basic")
            extended = pole_table(model.means, model.covs, pos, vel, system="extended", kp=rep.kp_max, kv=rep.kv,
                                  position_target=rep.position_target)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return f"<div>No pole table: {_escape(str(exc))}</div>"
        return pole_table_html(basic, extended, [state_color(i) for i in range(r.n_states)]) + \
            ('<div style="font-size:0.7em;color:#666"><b>basic</b>: the largest real part (1/s) of the poles of '
             "the state's own velocity field dx = M x + v, which the controller follows on the demonstrations "
             "(\"unstable\" is normal while a motion speeds up or fans out, the next states taking over; "
             "\"neutral\" where it rests). <b>extended</b>: the same for the controller at its full position gain "
             f"(kP = {rep.kp_max:.3g} 1/s², kV = {rep.kv:.3g} 1/s), as off the demonstrations: \"stable\" means it "
             "pulls the motion back.</div>")


def pole_table_html(basic: list[dict], extended: list[dict], colors: list[tuple[int, int, int]]) -> str:
    """An HTML table, one row per state: the largest real part of its poles (1/s) and what it
    means ("stable", "neutral" or "unstable", :func:`teach_app.model.pole_table`'s ``label``),
    for the state's own velocity field (basic) and the extended controller."""
    palette = {"stable": "#2b8a3e", "neutral": "#666666", "unstable": "#c92a2a"}

    def cell(row: dict) -> str:
        worst = max(complex(p).real for p in row["poles"])
        mark = row.get("label") or ("stable" if row["stable"] else "unstable")
        return f'<td style="color:{palette.get(mark, "#222")}" class="{mark}">{mark} ({worst:.3g})</td>'

    rows = [f'<tr><td><span style="color:{to_hex(colors[b["state"]])}">&#9679;</span> {b["state"] + 1}</td>'
            f'{cell(b)}{cell(e)}</tr>' for b, e in zip(basic, extended)]
    return ('<table class="poles" style="font-size:0.8em;width:100%"><tr><th>state</th><th>basic</th>'
            '<th>extended</th></tr>' + "".join(rows) + "</table>")
