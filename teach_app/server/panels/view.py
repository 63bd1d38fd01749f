"""The "View" panel: "Reset view" (the camera as when the page opened), "Show gizmos",
"Gizmo size" (a factor on the automatic sizes of :mod:`teach_app.server.gizmo_layout`) and
"Shadows" (off draws each frame about 2.5 times faster where the browser renders WebGL in
software, e.g. headless chromium's SwiftShader: ``teach-app bench page``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import viser

from teach_app.server.gizmo_layout import FACTOR_RANGE

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


class ViewPanel:
    def __init__(self, app: TeachingServer) -> None:
        self.app = app
        layout = app.gizmos
        gui = app.server.gui
        with gui.add_folder("View", order=0.5):
            self.reset = gui.add_button("Reset view", hint="Look at the robot as when the page opened.")
            self.show = gui.add_checkbox("Show gizmos", layout.visible,
                                         hint="Off: only look (the gizmos' handles are hidden and cannot be grabbed).")
            self.size = gui.add_slider("Gizmo size", min=FACTOR_RANGE[0], max=FACTOR_RANGE[1], step=0.05,
                                       initial_value=layout.factor,
                                       hint="Scale every gizmo (1: sized so that none covers another).")
            self.shadows = gui.add_checkbox("Shadows", True,
                                            hint="Off: faster drawing on a computer without a graphics card.")
        self.reset.on_click(lambda e: e.client is not None and app.reset_view(e.client))
        self.show.on_update(self._on_show)
        self.size.on_update(self._on_size)
        self.shadows.on_update(self._on_shadows)

    def _on_show(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.app.gizmos.set_visible(bool(self.show.value))

    def _on_size(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        try:
            self.app.gizmos.set_factor(float(self.size.value))
        except ValueError as exc:
            self.app.notify(str(exc), client_id=event.client_id, error=True)

    def _on_shadows(self, event: viser.GuiEvent) -> None:
        if event.client is not None:  # every tab, as the checkbox every tab shows
            self.app.server.scene.configure_default_lights(True, cast_shadow=bool(self.shadows.value))
