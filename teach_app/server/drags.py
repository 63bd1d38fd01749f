"""Gizmo events -> one worker thread, in order, latest-wins.

viser runs plain ``def`` callbacks in a 32-thread pool, out of order (an "end" can be handled
before the last "update"s). The app therefore registers ``async`` callbacks that only stamp the
event and call :meth:`EventWorker.submit` (non-blocking), and this single thread does the IK
and the recording. When IK falls behind the browser, consecutive updates of the same gizmo
from the same tab collapse to the newest, so the robot never lags a growing backlog.
"""

from __future__ import annotations

import collections
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

Phase = Literal["start", "update", "end"]


@dataclass(frozen=True)
class GizmoEvent:
    """One gizmo event as the server received it.

    ``t`` is the arrival time (``time.perf_counter()`` seconds); ``position (3,)`` and
    ``wxyz (4,)`` the gizmo pose in its parent frame (the world for our gizmos).
    """

    phase: Phase
    name: str
    client_id: int
    t: float
    position: np.ndarray
    wxyz: np.ndarray


class EventWorker:
    """A daemon thread calling ``handler(event)`` for every submitted :class:`GizmoEvent` in order.

    ``call(fn)`` queues an arbitrary function in the same stream, so actions that must not
    interleave with a drag (switching robots, loading a session) run between events.
    """

    def __init__(self, handler: Callable[[GizmoEvent], None], *, name: str = "teach-drags") -> None:
        self._handler = handler
        self._queue: collections.deque[GizmoEvent | Callable[[], None]] = collections.deque()
        self._cond = threading.Condition()
        self._stopped = False
        self._busy = False
        self.handled = 0
        self.coalesced = 0
        #: Seconds the handler took for each of the last gizmo events (benchmarks read it).
        self.durations: collections.deque[float] = collections.deque(maxlen=10_000)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, event: GizmoEvent) -> None:
        """Queue ``event``; returns at once (safe from viser's event loop)."""
        with self._cond:
            self._queue.append(event)
            self._cond.notify()

    def call(self, fn: Callable[[], None]) -> None:
        """Queue ``fn()`` to run on the worker after the events already queued."""
        with self._cond:
            self._queue.append(fn)
            self._cond.notify()

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until everything queued so far has been handled; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._queue or self._busy:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
        return True

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    def _next(self) -> GizmoEvent | Callable[[], None] | None:
        with self._cond:
            self._busy = False
            self._cond.notify_all()
            while not self._queue and not self._stopped:
                self._cond.wait()
            if self._stopped:
                return None
            item = self._queue.popleft()
            # Latest wins: skip updates superseded by a newer update of the same gizmo and tab.
            while (isinstance(item, GizmoEvent) and item.phase == "update" and self._queue
                   and isinstance(self._queue[0], GizmoEvent) and self._queue[0].phase == "update"
                   and self._queue[0].name == item.name and self._queue[0].client_id == item.client_id):
                item = self._queue.popleft()
                self.coalesced += 1
            self._busy = True
            return item

    def _run(self) -> None:
        while (item := self._next()) is not None:
            try:
                if isinstance(item, GizmoEvent):
                    start = time.perf_counter()
                    self._handler(item)
                    self.durations.append(time.perf_counter() - start)
                    self.handled += 1
                else:
                    item()
            except Exception:  # The worker must survive a bad event; the app reports it.
                traceback.print_exc()
