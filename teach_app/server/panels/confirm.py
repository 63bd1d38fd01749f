"""Questions in the page: a modal in one tab with a few choices and Cancel.

Used before anything that would lose work: replacing a file that holds another session, and
switching robot, opening, loading or starting a session while the current one has unsaved
changes (the app's :attr:`~teach_app.server.app.TeachingServer.unsaved`, the same truth the
Session panel shows).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import viser

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer

#: One choice: button label, button colour (None: the theme's), what it does.
Choice = tuple[str, "str | None", Callable[[], None]]


def ask(client: viser.ClientHandle, title: str, text: str, choices: Sequence[Choice]) -> viser.GuiModalHandle:
    """Show ``text`` in a modal titled ``title`` with one button per choice and "Cancel"; a
    button closes the modal, then runs its action."""
    with client.gui.add_modal(title) as modal:
        client.gui.add_markdown(text)
        buttons = [(client.gui.add_button(label, color=color), action) for label, color, action in choices]
        cancel = client.gui.add_button("Cancel")
    for button, action in buttons:
        def on_click(_: viser.GuiEvent, action: Callable[[], None] = action) -> None:
            modal.close()
            action()

        button.on_click(on_click)
    cancel.on_click(lambda _: modal.close())
    return modal


def unless_unsaved(app: TeachingServer, client: viser.ClientHandle | None, title: str, verb: str,
                   action: Callable[[bool], bool]) -> None:
    """Run ``action(discard=False)`` at once when nothing is unsaved; else ask, in a modal
    titled ``title``, "Save and <verb>" or "Discard changes and <verb>" (both run
    ``action(True)``) or Cancel."""
    if not app.unsaved or client is None:
        action(False)
        return
    name = app.session_name
    text = (f"The current {app.robot} session{f' **{name}**' if name else ''} has **unsaved changes**. "
            "Save it first, or discard them?")

    def save_then() -> None:
        try:
            app.save_session()
        except ValueError as exc:  # e.g. its file now holds another session
            app.notify(f"Not saved, nothing changed: {exc}", client_id=client.client_id, error=True)
            return
        action(True)

    ask(client, title, text,
        [(f"Save and {verb}", None, save_then), (f"Discard changes and {verb}", "red", lambda: action(True))])
