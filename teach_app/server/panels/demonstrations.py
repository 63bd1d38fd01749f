"""The "Demonstrations" panel: one folder per demonstration (name, duration, samples) with
rename, enable/disable, replay and delete. Colours match the ``/demos/<i>`` lines."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import viser

from teach_app.server.scene import demo_color

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


class DemonstrationsPanel:
    """Rebuilt only when the list (names, order, enabled flags) changes, so typing a name
    is not interrupted by unrelated refreshes."""

    def __init__(self, app: TeachingServer) -> None:
        self.app = app
        self.folder = app.server.gui.add_folder("Demonstrations", order=1)
        with self.folder:
            self.summary = app.server.gui.add_markdown("No demonstrations yet.")
        self._items: list[Any] = []
        self._signature: tuple = ()

    def refresh(self) -> None:
        session = self.app.session
        if session is None:
            return
        demos = list(session.demonstrations)
        signature = tuple((d.uid, d.name, d.enabled) for d in demos)
        if signature == self._signature:
            return
        self._signature = signature
        for item in self._items:
            item.remove()
        self._items.clear()
        enabled = sum(d.enabled for d in demos)
        self.summary.content = (f"**{len(demos)}** demonstration{'s' if len(demos) != 1 else ''}, {enabled} enabled."
                                if demos else "No demonstrations yet: drag the gizmo at the robot's hand.")
        gui = self.app.server.gui
        with self.folder:
            for i, demo in enumerate(demos):
                folder = gui.add_folder(f"{i + 1}. {demo.name}", expand_by_default=False)
                self._items.append(folder)
                with folder:
                    self._add_item(gui, i, demo)

    def _add_item(self, gui: viser.GuiApi, i: int, demo: Any) -> None:
        app = self.app
        gui.add_markdown(f"{demo.t[-1] - demo.t[0]:.2f} s, {demo.n_samples} samples at "
                         f"{demo.dt * 1000:.0f} ms ({demo.source})")
        name = gui.add_text("Name", initial_value=demo.name)
        enabled = gui.add_checkbox("Enabled", demo.enabled, hint="Use it for learning.")
        replay = gui.add_button("Replay", color=demo_color(i), hint="Play it on the robot.")
        delete = gui.add_button("Delete", color="red")

        @name.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None and name.value.strip() and name.value != demo.name:
                try:
                    app.rename_demonstration(i, name.value.strip())
                except ValueError as exc:
                    app.notify(str(exc), client_id=event.client_id, error=True)

        @enabled.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                app.set_demonstration_enabled(i, enabled.value)

        replay.on_click(lambda e: app.demonstrating.replay(i))
        delete.on_click(lambda e: app.delete_demonstration(i))
