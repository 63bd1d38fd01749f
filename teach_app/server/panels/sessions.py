"""The "Session" panel: save (by name, atomically), download, upload, open a saved session,
new session, and the unsaved-changes indicator."""

from __future__ import annotations

from typing import TYPE_CHECKING

import viser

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

    def refresh(self) -> None:
        app = self.app
        session = app.session
        if session is None:
            return
        path = app.store.file_of(session)
        where = f"file `{path.name}`" if path is not None else "no file yet (the first autosave makes one)"
        flag = "**unsaved changes**" if session.dirty else "nothing unsaved"
        self.state.content = f"{session.robot} session, {where}: {flag}."
        listed = tuple(app.saved_sessions()) or ("",)
        if listed != self._listed:
            self._listed = listed
            self.saved.options = listed
        if not self.name.value and path is not None:
            self.name.value = path.stem

    def _on_save(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        try:
            self.app.save_session(self.name.value.strip() or None)
        except (ValueError, OSError) as exc:
            self.app.notify(f"Could not save: {exc}", client_id=event.client_id, error=True)

    def _on_upload(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        file = self.upload.value
        self.app.load_session_bytes(file.content, file.name, client_id=event.client_id)

    def _on_open(self, event: viser.GuiEvent) -> None:
        if event.client is not None and self.saved.value:
            self.app.open_saved_session(self.saved.value, client_id=event.client_id)

    def _on_new(self, event: viser.GuiEvent) -> None:
        if event.client is not None and not self.app.new_session():
            self.app.notify("The session has unsaved changes: save it first (or delete them).",
                            client_id=event.client_id, error=True)
