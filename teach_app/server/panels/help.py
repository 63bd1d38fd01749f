"""The "Help" panel: static/help.md, collapsed."""

from __future__ import annotations

from typing import TYPE_CHECKING

from teach_app.resources import STATIC_DIR, MissingDataError, require

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


class HelpPanel:
    def __init__(self, app: TeachingServer) -> None:
        try:
            text = require(STATIC_DIR / "help.md").read_text(encoding="utf-8")
        except MissingDataError as exc:  # The page works without its help text; say what is missing.
            print(f"teach-app: {exc}")
            text = f"(The help text is missing: {exc})"
        with app.server.gui.add_folder("Help", order=10, expand_by_default=False):
            app.server.gui.add_markdown(text)
