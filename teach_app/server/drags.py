"""Gizmo events -> one worker thread, in order, latest-wins.

viser runs plain ``def`` callbacks in a 32-thread pool, out of order (an "end" can be handled
before the last "update"s). :meth:`EventWorker.bind` therefore registers ``async`` callbacks
that only stamp the event and call :meth:`EventWorker.submit` (non-blocking), and this single
thread does the IK and the recording. When IK falls behind the browser, the updates of one gizmo from one tab
collapse into one queued update holding the newest pose (per gizmo, not only when
consecutive: alternating updates of two gizmos coalesce too), so the queue never grows
beyond a few entries per gizmo and a flood of updates cannot starve the buttons.
"""

from __future__ import annotations

import collections
import enum
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser


class Phase(enum.StrEnum):
    """Where a gizmo event is in its drag (viser's ``TransformControlsEvent.phase``)."""

    START = "start"
    UPDATE = "update"
    END = "end"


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

    def __post_init__(self) -> None:
        object.__setattr__(self, "phase", Phase(self.phase))  # viser's plain string, checked


class EventWorker:
    """A daemon thread calling ``handler(event)`` for every submitted :class:`GizmoEvent` in order.

    ``call(fn)`` queues an arbitrary function in the same stream, so actions that must not
    interleave with a drag (switching robots, loading a session) run between events.

    Latest wins, per gizmo and tab: an update for a (gizmo, tab) that already has an update
    waiting replaces that update's pose in place. A start or end of that gizmo, or a
    ``call``, closes the waiting update, so an update never moves before a start, end or
    call that was submitted before it.
    """

    def __init__(self, handler: Callable[[GizmoEvent], None], *, name: str = "teach-drags") -> None:
        self._handler = handler
        self._queue: collections.deque[list] = collections.deque()  # [position, item]
        self._waiting: dict[tuple[str, int], list] = {}  # (gizmo, tab) -> its queued update
        self._cond = threading.Condition()
        self._stopped = False
        self._busy = False
        self._submitted = 0  # position of the newest queued item
        self._finished = 0   # position of the newest handled item
        self.handled = 0
        self.coalesced = 0
        #: Seconds the handler took for each of the last gizmo events (benchmarks read it).
        self.durations: collections.deque[float] = collections.deque(maxlen=10_000)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, event: GizmoEvent) -> None:
        """Queue ``event``; returns at once (safe from viser's event loop)."""
        key = (event.name, event.client_id)
        with self._cond:
            if event.phase is Phase.UPDATE:
                slot = self._waiting.get(key)
                if slot is not None:  # the newest pose, at the queued update's place
                    slot[1] = event
                    self.coalesced += 1
                    return
                self._append(event)
                self._waiting[key] = self._queue[-1]
            else:
                self._waiting.pop(key, None)
                self._append(event)

    def bind(self, handle: viser.TransformControlsHandle) -> None:
        """Stamp the events of gizmo ``handle`` in viser's event loop and submit them here."""
        async def on_update(event: viser.TransformControlsEvent) -> None:
            # async: runs in order on viser's event loop; only stamps and queues, never blocks.
            self.submit(GizmoEvent(event.phase, handle.name, event.client_id, time.perf_counter(),
                                   np.array(handle.position, dtype=float), np.array(handle.wxyz, dtype=float)))

        handle.on_update(on_update)

    def call(self, fn: Callable[[], None]) -> None:
        """Queue ``fn()`` to run on the worker after the events already queued."""
        with self._cond:
            self._waiting.clear()
            self._append(fn)

    def _append(self, item: GizmoEvent | Callable[[], None]) -> None:
        self._submitted += 1
        self._queue.append([self._submitted, item])
        self._cond.notify()

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until everything queued so far has been handled (not what is queued meanwhile);
        False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            target = self._submitted
            while self._finished < target:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stopped:
                    return False
                self._cond.wait(remaining)
        return True

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    def _next(self, done: int) -> list | None:
        with self._cond:
            self._busy = False
            self._finished = max(self._finished, done)
            self._cond.notify_all()
            while not self._queue and not self._stopped:
                self._cond.wait()
            if self._stopped:
                return None
            slot = self._queue.popleft()
            item = slot[1]
            if isinstance(item, GizmoEvent):
                key = (item.name, item.client_id)
                if self._waiting.get(key) is slot:
                    del self._waiting[key]
            self._busy = True
            return slot

    def _run(self) -> None:
        done = 0
        while (slot := self._next(done)) is not None:
            done, item = slot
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
            if self._queue:
                # Under a flood, let a GUI callback waiting for the app lock take it now:
                # the lock is not fair, and this thread would take it again at once.
                time.sleep(0.0005)
