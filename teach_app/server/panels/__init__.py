"""The GUI panels. Each panel is a class taking the app; it builds its widgets in a folder and
may define ``refresh()``, which the app calls after every state change. Panels only call the
app's and its components' methods (every user action is one), so the page and a script do the
same things. A panel imports the app's module for its type hints only.

More panels plug in with :meth:`TeachingServer.add_panel` or by adding them to
:func:`default_panels`.
"""

from __future__ import annotations

from typing import Any

from teach_app.server.panels.demonstrations import DemonstrationsPanel
from teach_app.server.panels.help import HelpPanel
from teach_app.server.panels.model import ModelPanel
from teach_app.server.panels.playback import PlaybackPanel
from teach_app.server.panels.sessions import SessionPanel
from teach_app.server.panels.teach import TeachPanel
from teach_app.server.panels.view import ViewPanel


def default_panels() -> list[Any]:
    """Panel classes of the teaching page, in the order they are built (each folder has its
    own place on the page)."""
    return [TeachPanel, DemonstrationsPanel, SessionPanel, HelpPanel, ModelPanel, PlaybackPanel, ViewPanel]
