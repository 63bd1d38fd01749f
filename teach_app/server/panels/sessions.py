"""The "Session" panel: save (by name, atomically), download, upload, open a saved session,
new session, and the unsaved-changes indicator.

The name box shows the session's own name (its file's) whenever another session is shown
(opened, loaded, switched to with the robot); a Save that would replace a file holding
another session asks first, and so do Open, Load and New while the current session has
unsaved changes -- the same :attr:`~teach_app.server.app.TeachingServer.unsaved` this panel
shows.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import viser

from teach_app.server.panels.confirm import ask, unless_unsaved
from teach_app.server.store import SaveConflict

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


class SessionPanel:
    def __init__(self, app: TeachingServer) -> None:
        self.app = app
        gui = app.server.gui
        with gui.add_folder("Session", order=2):
            self.state = gui.add_markdown("")
            self.name = gui.add_text("Session name", initial_value="",
                                     hint="Letters, digits, - and _; saved as <name>.h5 in the sessions folder.")
            self.save = gui.add_button("Save session")
            self.download = gui.add_button("Download session", hint="The .h5 file to your computer.")
            self.upload = gui.add_upload_button("Load session", mime_type=".h5",
                                                hint="Open a .h5 session file from your computer.")
            self.saved = gui.add_dropdown("Saved sessions", ("",), initial_value="")
            self.open = gui.add_button("Open session")
            self.new = gui.add_button("New session", hint="An empty session for this robot.")
        self.save.on_click(self._on_save)
        self.download.on_click(lambda e: e.client is not None and app.download_session(e.client))
        self.upload.on_upload(self._on_upload)
        self.open.on_click(self._on_open)
        self.new.on_click(self._on_new)
        self._listed: tuple[str, ...] = ()
        self._shown: tuple[int, str] | None = None  # (id of the session, name) last put in the box

    def refresh(self) -> None:
        app = self.app
        session = app.session
        if session is None:
            return
        path = app.store.file_of(session)
        name = app.session_name
        where = f"file `{path.name}`" if path is not None else "no file yet (the first autosave makes one)"
        flag = "**unsaved changes**" if app.unsaved else "nothing unsaved"
        self.state.content = f"{session.robot} session **{name or '(not saved yet)'}**, {where}: {flag}."
        listed = tuple(app.saved_sessions()) or ("",)
        if listed != self._listed:
            self._listed = listed
            self.saved.options = listed
        shown = (id(session), name)
        if shown != self._shown:
            # Another session: its own name. The same session under a new name (its first
            # autosave, a save): the new name, unless the person is typing one.
            if self._shown is None or shown[0] != self._shown[0] or self.name.value.strip() in ("", self._shown[1]):
                self.name.value = name
            self._shown = shown

    def _on_save(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self._save(event.client, self.name.value.strip() or None, replace=False)

    def _save(self, client: viser.ClientHandle, name: str | None, *, replace: bool) -> None:
        app = self.app
        try:
            app.save_session(name, replace=replace)
        except SaveConflict as conflict:
            what = conflict.stored.describe() if conflict.stored is not None else "a file that is not a readable session"
            ask(client, f"Replace {conflict.path.name}?",
                f"**{conflict.path.name}** holds another session: {what}. Saving this {app.robot} session "
                f"there replaces it (the other one is kept as `{conflict.path.name}.bak` until the next save "
                "to that name). Replace it, or cancel and choose another name?",
                [(f"Replace {conflict.path.name}", "red", lambda: self._save(client, name, replace=True))])
        except (ValueError, OSError) as exc:
            app.notify(f"Could not save: {exc}", client_id=client.client_id, error=True)

    def _on_upload(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        file = self.upload.value
        content, filename, client_id = file.content, file.name, event.client_id
        unless_unsaved(self.app, event.client, f"Load {filename}?", "load",
                       lambda discard: self.app.load_session_bytes(content, filename, client_id=client_id,
                                                                   discard=discard))

    def _on_open(self, event: viser.GuiEvent) -> None:
        if event.client is None or not self.saved.value:
            return
        name, client_id = self.saved.value, event.client_id
        unless_unsaved(self.app, event.client, f"Open {name}?", "open",
                       lambda discard: self.app.open_saved_session(name, discard=discard, client_id=client_id))

    def _on_new(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            unless_unsaved(self.app, event.client, "New session?", "start a new one",
                           lambda discard: self.app.new_session(discard=discard))
