"""The "Demonstrations" panel: a list a person can read, and the controls for one of them.

The list shows every demonstration on one line (a swatch of its ``/demos/<i>`` colour, its
number, name, duration and samples; "not used" when disabled). Below it, "Demonstration"
chooses the one that "Name", "Enabled", "Replay" and "Delete" act on; "Undo delete" brings
back the one deleted last. One set of controls, not a folder per demonstration: collapsed
folders looked like empty input boxes, and a hundred demonstrations made a thousand widgets.
"Replay" has the selected demonstration's colour (never a red, see
:func:`~teach_app.server.scene.demo_color`); "Delete" is red, with a trash icon, below it.
"""

from __future__ import annotations

import html
from typing import TYPE_CHECKING, Any

import viser

from teach_app.server.scene import demo_color

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer

#: The "Demonstration" dropdown's option while there is none.
NONE = "(none yet)"


def entry_label(i: int, demo: Any) -> str:
    """The list line of demonstration ``i``: "1. demo 1 · 2.30 s · 231 samples"."""
    return f"{i + 1}. {demo.name} · {demo.t[-1] - demo.t[0]:.2f} s · {demo.n_samples} samples"


def option_label(i: int, demo: Any) -> str:
    """The "Demonstration" dropdown's option for demonstration ``i``: "1. demo 1"."""
    return f"{i + 1}. {demo.name}"


def list_html(demos: list[Any]) -> str:
    """The list: one ``<div class="demo-entry">`` per demonstration (names escaped)."""
    if not demos:
        return '<div style="font-size:0.9em">No demonstrations yet: drag the gizmo at the robot\'s hand.</div>'
    enabled = sum(d.enabled for d in demos)
    rows = [f'<div style="font-size:0.9em;margin-bottom:0.3em"><b>{len(demos)}</b> '
            f'demonstration{"s" if len(demos) != 1 else ""}, {enabled} enabled.</div>']
    for i, demo in enumerate(demos):
        r, g, b = demo_color(i)
        muted = "" if demo.enabled else ";opacity:0.55"
        rows.append(
            f'<div class="demo-entry" data-index="{i}" style="display:flex;align-items:center;gap:0.5em;'
            f'font-size:0.85em;line-height:1.6{muted}">'
            f'<span style="flex:none;width:0.9em;height:0.9em;border-radius:2px;background:rgb({r},{g},{b})"></span>'
            f'<span>{html.escape(entry_label(i, demo))}{"" if demo.enabled else " · not used"}</span></div>')
    return "".join(rows)


class DemonstrationsPanel:
    """Updated in place when the list (names, order, enabled flags) changes; the selection
    follows its demonstration (by id) through renames, deletes and undos."""

    def __init__(self, app: TeachingServer) -> None:
        self.app = app
        gui = app.server.gui
        self.folder = gui.add_folder("Demonstrations", order=1)
        with self.folder:
            self.summary = gui.add_html(list_html([]))
            self.undo = gui.add_button("Undo delete", visible=False, icon=viser.Icon.ARROW_BACK_UP,
                                       hint="Bring back the demonstration deleted last.")
            self.choice = gui.add_dropdown("Demonstration", (NONE,), visible=False,
                                           hint="The demonstration that Name, Enabled, Replay and Delete act on.")
            self.name = gui.add_text("Name", initial_value="", visible=False)
            self.enabled = gui.add_checkbox("Enabled", True, visible=False, hint="Use it for learning.")
            self.replay = gui.add_button("Replay", visible=False, icon=viser.Icon.PLAYER_PLAY,
                                         hint="Play it on the robot (the button has the colour of its line).")
            self.delete = gui.add_button("Delete", visible=False, color="red", icon=viser.Icon.TRASH,
                                         hint="Remove it (Undo delete above brings it back).")
        self._signature: tuple = ()
        self._selected: str | None = None  # the uid of the chosen demonstration
        self.undo.on_click(lambda e: e.client is not None and app.undo_delete())
        self.choice.on_update(self._chosen)
        self.name.on_update(self._renamed)
        self.enabled.on_update(self._enabled)
        self.replay.on_click(lambda e: (i := self._index()) is not None and app.demonstrating.replay(i))
        self.delete.on_click(lambda e: (i := self._index()) is not None and app.delete_demonstration(i))

    def _demos(self) -> list[Any]:
        return list(self.app.session.demonstrations) if self.app.session is not None else []

    def _index(self) -> int | None:
        """The chosen demonstration's index now, None when there is none."""
        for i, demo in enumerate(self._demos()):
            if demo.uid == self._selected:
                return i
        return None

    def _chosen(self, event: viser.GuiEvent) -> None:
        for i, demo in enumerate(self._demos()):
            if option_label(i, demo) == self.choice.value:
                if demo.uid != self._selected:
                    self._selected = demo.uid
                    self._show()
                return

    def _renamed(self, event: viser.GuiEvent) -> None:
        i = self._index()
        if event.client is None or i is None:
            return
        name = self.name.value.strip()
        if name and name != self._demos()[i].name:
            try:
                self.app.rename_demonstration(i, name)
            except ValueError as exc:
                self.app.notify(str(exc), client_id=event.client_id, error=True)

    def _enabled(self, event: viser.GuiEvent) -> None:
        i = self._index()
        if event.client is not None and i is not None:
            self.app.set_demonstration_enabled(i, self.enabled.value)

    def refresh(self) -> None:
        if self.app.session is None:
            return
        undoable = self.app.undoable
        self.undo.visible = undoable is not None
        if undoable is not None:
            self.undo.label = f"Undo delete ({undoable})"
        demos = self._demos()
        signature = tuple((d.uid, d.name, d.enabled) for d in demos)
        if signature == self._signature:
            return
        known = {uid for uid, _, _ in self._signature}
        new = [d.uid for d in demos if d.uid not in known]
        self._signature = signature
        self.summary.content = list_html(demos)
        if new or self._index() is None:  # a recording or an undo is what the person looks at next
            self._selected = new[-1] if new else demos[-1].uid if demos else None
        self._show()

    def _show(self) -> None:
        """The controls for the chosen demonstration (hidden when there is none)."""
        demos = self._demos()
        i = self._index()
        for handle in (self.choice, self.name, self.enabled, self.replay, self.delete):
            handle.visible = i is not None
        if i is None:
            self.choice.options = (NONE,)
            return
        demo = demos[i]
        self.choice.options = tuple(option_label(j, d) for j, d in enumerate(demos))
        self.choice.value = option_label(i, demo)
        if self.name.value != demo.name:
            self.name.value = demo.name
        if self.enabled.value != demo.enabled:
            self.enabled.value = demo.enabled
        self.replay.color = demo_color(i)
