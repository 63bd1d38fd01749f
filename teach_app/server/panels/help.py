"""The "Help" panel: static/help.md, collapsed."""

from __future__ import annotations

from typing import TYPE_CHECKING

from teach_app import STATIC_DIR

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


class HelpPanel:
    def __init__(self, app: TeachingServer) -> None:
        path = STATIC_DIR / "help.md"
        text = path.read_text(encoding="utf-8") if path.is_file() else f"(help text missing: {path})"
        with app.server.gui.add_folder("Help", order=10, expand_by_default=False):
            app.server.gui.add_markdown(text)
