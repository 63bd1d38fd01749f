"""The "Playback" panel: controller choice, DMP toggle, "Reproduce", the list of kept
reproductions with play / pause / speed / time scrubber, and joint-trajectory CSV export.

Shift-click in the scene moves the start point (the ray's point nearest the current start).
Reproduce, seek (while paused) and export queue their work on
:class:`~teach_app.server.reproducing.Reproducing`'s thread, which reports failures in its
``error``; play, pause and choosing a reproduction only flip the player's state, at once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import viser

from teach_app.server.events import PlaybackEvent
from teach_app.server.guards import markdown_text
from teach_app.server.reproducing import SPEED_RANGE

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


class PlaybackPanel:
    def __init__(self, app: TeachingServer) -> None:
        self.rep = rep = app.reproducing
        gui = app.server.gui
        with gui.add_folder("Playback", order=4):
            gui.add_markdown("Drag the **start** gizmo (or shift-click in the scene), then Reproduce. "
                             "While it plays, drag the hand's gizmo to push the robot.")
            self.controller = gui.add_dropdown("Controller", ("auto", "lqr", "extended", "basic"), initial_value=rep.controller,
                                               hint="auto: lqr for a task-parameterized model, else extended. lqr: "
                                                    "minimal-intervention tracking of the fused states (docs/landmarks.md); "
                                                    "extended: the acceleration controller of the paper's eq. 3-5 (with the "
                                                    "measured defaults, docs/method.md); basic: Euler on the GMR velocity.")
            self.dmp = gui.add_checkbox("Show DMP", rep.show_dmp, hint="Also draw a DMP reproduction from the same start.")
            self.reproduce = gui.add_button("Reproduce", hint="From the start point, with the landmarks where they are now.")
            self.items = gui.add_dropdown("Reproductions", ("-",), initial_value="-")
            self.play = gui.add_button("Play")
            self.pause = gui.add_button("Pause")
            self.speed = gui.add_slider("Speed", min=SPEED_RANGE[0], max=SPEED_RANGE[1], step=0.1,
                                        initial_value=rep.speed)
            self.time = gui.add_slider("Time", min=0.0, max=1.0, step=0.01, initial_value=0.0,
                                       hint="Seconds into the reproduction.")
            self.export = gui.add_button("Export joints CSV", hint="The played joint trajectory (time, joints; s, rad).")
            self.status = gui.add_markdown("")
        self.controller.on_update(lambda e: setattr(rep, "controller", self.controller.value))
        self.dmp.on_update(lambda e: setattr(rep, "show_dmp", bool(self.dmp.value)))
        self.reproduce.on_click(lambda e: rep.request())
        self.items.on_update(self._on_select)
        self.play.on_click(lambda e: self._safe(rep.play))
        self.pause.on_click(lambda e: rep.pause())
        self.speed.on_update(lambda e: self._safe(lambda: setattr(rep, "speed", float(self.speed.value))))
        self.time.on_update(lambda e: e.client is not None and rep.seek(float(self.time.value)))
        self.export.on_click(self._on_export)
        app.server.scene.on_click(modifier="shift")(
            lambda e: rep.pick_start(np.array(e.ray_origin), np.array(e.ray_direction)))
        rep.on_update(self._on_rep)

    def _safe(self, fn) -> None:
        try:
            fn()
        except ValueError as exc:
            self.status.content = markdown_text(str(exc))

    def _on_select(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        names = [item.name for item in self.rep.items]
        if self.items.value in names:
            self._safe(lambda: self.rep.play(names.index(self.items.value), from_start=True))

    def _on_export(self, event: viser.GuiEvent) -> None:
        client = event.client
        if client is None or self.rep.current is None:
            self.status.content = "No reproduction to export yet: press Reproduce."
            return
        self.rep.export(self.rep.current, client.send_file_download)

    def _on_rep(self, event: PlaybackEvent) -> None:
        rep = self.rep
        if event is PlaybackEvent.LIST:
            names = tuple(item.name for item in rep.items) or ("-",)
            self.items.options = names
            if rep.current is not None:
                self.items.value = names[rep.current]
            elif self.items.value not in names:
                self.items.value = names[0]
            if rep.current is None:  # another session: nothing of the previous one stays
                self.time.value = 0.0
                self.status.content = (f"{len(rep.items)} stored reproduction{'s' if len(rep.items) != 1 else ''}: "
                                       "choose one to play it." if rep.items else "No reproduction yet: press Reproduce.")
        if rep.current is not None and rep.current < len(rep.items):
            item = rep.items[rep.current]
            if event is PlaybackEvent.LIST:
                self.time.max = float(item.t[-1])
            if event in (PlaybackEvent.LIST, PlaybackEvent.TIME):  # only then: never overwrite a scrub the user just made
                self.time.value = float(item.t[min(rep.k, item.n - 1)])
            err = float(np.max(item.ik_error[item.q_valid])) if item.q_valid.any() else 0.0
            pushes = f", {len(item.perturb)} pushes" if item.perturb else ""
            problem = item.problem  # stopped, missed the end landmark, or beyond the robot's reach
            note = item.settings.get("message")
            self.status.content = (f"**{markdown_text(item.name)}**: {item.t[-1]:.2f} s, "
                                   f"{'playing' if rep.playing else 'paused'}{pushes}; "
                                   f"largest IK error {err * 1000:.1f} mm" +
                                   (f"\n\n**Did not reach its end**: {markdown_text(problem)}" if problem else
                                    f"\n\nNote: {markdown_text(str(note))}" if note else ""))
        if rep.error:
            self.status.content = markdown_text(rep.error)
