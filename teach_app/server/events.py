"""What the server's components tell their listeners (the panels, tests, scripts): typed event
kinds, and one way to call the listeners.

Each kind is a :class:`enum.StrEnum`, so it also equals its plain name (``ModelEvent.MODEL ==
"model"``) for a script that listens without importing this module.
"""

from __future__ import annotations

import enum
import traceback
from collections.abc import Callable
from typing import Generic, TypeVar


class ModelEvent(enum.StrEnum):
    """:class:`~teach_app.server.modeling.Modeling`'s updates."""

    PROGRESS = "progress"    # the running fit moved on (``Modeling.progress``)
    MODEL = "model"          # the shown models changed and are drawn (``Modeling.results``)
    HIGHLIGHT = "highlight"  # the lit state changed (``Modeling.active_state``)
    SETTINGS = "settings"    # K, its choice or the orientation changed by the app (a session opened, the K in use)
    LAYOUT = "layout"        # the landmarks moved: a task-parameterized model's fused states changed


class PlaybackEvent(enum.StrEnum):
    """:class:`~teach_app.server.reproducing.Reproducing`'s updates."""

    LIST = "list"    # the reproductions changed (``Reproducing.items``, ``current``)
    TIME = "time"    # the step shown moved (``Reproducing.k``)
    STATE = "state"  # playing or paused, or an error (``Reproducing.playing``, ``error``)


E = TypeVar("E", bound=enum.StrEnum)


class Listeners(Generic[E]):
    """Callbacks ``callback(event)``, called in the order they were added."""

    def __init__(self) -> None:
        self._callbacks: list[Callable[[E], None]] = []

    def add(self, callback: Callable[[E], None]) -> None:
        self._callbacks.append(callback)

    def emit(self, event: E) -> None:
        """Call every listener; a listener's failure is printed and stops nothing (a panel's
        error must not stop learning or playback)."""
        for callback in self._callbacks:
            try:
                callback(event)
            except Exception:
                traceback.print_exc()
