"""The "Demonstrations" panel: one folder per demonstration, labelled with its name, duration
and samples (readable while collapsed), with rename, enable/disable, replay and delete, and an
"Undo delete" at the top after a delete. "Replay" has the colour of the ``/demos/<i>`` line
(never a red, see :func:`~teach_app.server.scene.demo_color`); "Delete" is red, with a
trash icon, below it."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import viser

from teach_app.server.scene import demo_color

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


def entry_label(i: int, demo: Any) -> str:
    """The folder label of demonstration ``i``: "1. demo 1 · 2.30 s · 231 samples"."""
    return f"{i + 1}. {demo.name} · {demo.t[-1] - demo.t[0]:.2f} s · {demo.n_samples} samples"


class DemonstrationsPanel:
    """Rebuilt only when the list (names, order, enabled flags) changes, so typing a name
    is not interrupted by unrelated refreshes."""

    def __init__(self, app: TeachingServer) -> None:
        self.app = app
        gui = app.server.gui
        self.folder = gui.add_folder("Demonstrations", order=1)
        with self.folder:
            self.summary = gui.add_markdown("No demonstrations yet.")
            self.undo = gui.add_button("Undo delete", visible=False, icon=viser.Icon.ARROW_BACK_UP,
                                       hint="Bring back the demonstration deleted last.")
        self.undo.on_click(lambda e: e.client is not None and app.undo_delete())
        self._items: list[Any] = []
        self._signature: tuple = ()

    def refresh(self) -> None:
        session = self.app.session
        if session is None:
            return
        undoable = self.app.undoable
        self.undo.visible = undoable is not None
        if undoable is not None:
            self.undo.label = f"Undo delete ({undoable})"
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
                folder = gui.add_folder(entry_label(i, demo), expand_by_default=False)
                self._items.append(folder)
                with folder:
                    self._add_item(gui, i, demo)

    def _add_item(self, gui: viser.GuiApi, i: int, demo: Any) -> None:
        app = self.app
        gui.add_markdown(f"{demo.t[-1] - demo.t[0]:.2f} s, {demo.n_samples} samples at "
                         f"{demo.dt * 1000:.0f} ms ({demo.source}){'' if demo.enabled else ', not used for learning'}")
        name = gui.add_text("Name", initial_value=demo.name)
        enabled = gui.add_checkbox("Enabled", demo.enabled, hint="Use it for learning.")
        replay = gui.add_button("Replay", color=demo_color(i), icon=viser.Icon.PLAYER_PLAY,
                                hint="Play it on the robot (the button has the colour of its line).")
        delete = gui.add_button("Delete", color="red", icon=viser.Icon.TRASH,
                                hint="Remove it (Undo delete at the top of this panel brings it back).")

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
