"""The GUI panels. Each panel is a class taking the app; it builds its widgets in a folder and
may define ``refresh()``, which the app calls after every state change. Panels only call the
app's methods (every user action is one), so the page and a script do the same things.

More panels (model, playback) plug in with :meth:`TeachingServer.add_panel` or by adding them
to :func:`default_panels`.
"""

from __future__ import annotations

from typing import Any


def default_panels() -> list[Any]:
    """Panel classes of the teaching page, top to bottom."""
    from teach_app.server.panels.demonstrations import DemonstrationsPanel
    from teach_app.server.panels.help import HelpPanel
    from teach_app.server.panels.sessions import SessionPanel
    from teach_app.server.panels.teach import TeachPanel

    return [TeachPanel, DemonstrationsPanel, SessionPanel, HelpPanel]
