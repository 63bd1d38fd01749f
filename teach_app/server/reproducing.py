"""Reproductions: from the start gizmo with the landmarks where they are now, to joint motion
played on the robot, pushable while it plays.

"Reproduce" (:meth:`Reproducing.reproduce`) builds a :class:`~teach_app.model.Reproducer`
from every frame's model with each landmark's *current* pose as its
:class:`~teach_app.model.TaskFrame`, rolls out from the ``/gizmos/start`` point, draws
``/reproductions/<i>``, turns it into joint angles with the rig's IK (a copy of the rig, so the
drag worker's solver is never shared) and plays it. Perturbation: while it plays, the hand's
gizmo is routed here; each drag update adds a displacement at the step being played
(``Reproducer.rollout(perturb=)``), the rollout is recomputed from the start with all the
pushes so far (its past is unchanged, the forward variable keeps its history) and playback
continues from the pushed state, solving IK step by step.

Threads: the slow work (reproduce, seek while paused, export) is queued on a one-thread
executor, whose failures are reported in :attr:`Reproducing.error` (and a "state" update) --
nothing fails silently behind a button; play and pause only flip the player's state. The player
is its own thread and survives any error of a step (it stops and says why). Gizmo handlers run
on the app's drag worker and only store the pushed position.
"""

from __future__ import annotations

import re
import threading
import time
import traceback
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from teach_app.learning import reproduction
from teach_app.learning.reproduction import Played
from teach_app.learning.training_data import frame_effector, session_frames
from teach_app.robot import Rig, load_rig
from teach_app.server.drags import GizmoEvent, Phase
from teach_app.server.events import Listeners, PlaybackEvent
from teach_app.server.guards import in_range
from teach_app.server.scene import ReproductionLines, add_start_gizmo
from teach_app.session import SessionError

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer

#: Playback speed factors allowed (the "Speed" slider's range).
SPEED_RANGE = (0.1, 3.0)


class Reproducing:
    """The app's reproductions and their playback (see the module docstring).

    Attributes:
        items: the kept reproductions, ``/reproductions/<i>`` for ``items[i]``.
        current: index of the one being played (or last played), or None.
        k: the step shown on the robot.
        speed: playback speed factor, within :data:`SPEED_RANGE`.
        error: what went wrong in the last queued job or playback (None when all went well).
        played: ``(k, q (J,), effector world position (3,))`` of every step shown, since the
            last play started (tests compare FK with the reproduction).
    """

    def __init__(self, app: TeachingServer, lock: threading.RLock) -> None:
        self.app = app
        self._lock = lock  # the app state's: the session is read and its reproductions changed under it
        self.items: list[Played] = []
        self.current: int | None = None
        self.k = 0
        self._speed = 1.0
        self.controller = "auto"  # the model's default: "lqr" for a TP-HMM, else "extended"
        self.show_dmp = False
        self.played: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.error: str | None = None
        self.start: np.ndarray | None = None
        self.start_moved = False
        self._rigs: dict[str, Rig] = {}
        self._ik_lock = threading.Lock()
        self._cond = threading.Condition()
        self._playing = False
        self._push: np.ndarray | None = None
        self._dragging = False
        self._closed = False
        self._last_emit = 0.0  # perf_counter of the player's last "time" update
        self._session_id: int | None = None
        self._lines = ReproductionLines(app.server)
        self._listeners: Listeners[PlaybackEvent] = Listeners()
        self._gizmo: Any = None
        self._placed: tuple[Any, np.ndarray] | None = None  # (what it was placed for, where)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="teach-reproduce")
        self._player = threading.Thread(target=self._play_loop, name="teach-player", daemon=True)
        self._player.start()
        app.on_change(self._on_app_change)

    # -- public API ------------------------------------------------------------------------
    def on_update(self, callback: Callable[[PlaybackEvent], None]) -> None:
        """``callback(event)`` after a change (:class:`~teach_app.server.events.PlaybackEvent`)."""
        self._listeners.add(callback)

    def set_start(self, position: np.ndarray) -> None:
        """Move the start point (and its gizmo) to world ``position (3,)``."""
        self.start = np.asarray(position, dtype=float).reshape(3).copy()
        self.start_moved = True
        if self._gizmo is not None:
            self._gizmo.position = self.start

    def pick_start(self, ray_origin: np.ndarray, ray_direction: np.ndarray) -> np.ndarray:
        """The start point from a click: the point of the ray nearest to the current start."""
        o, d = np.asarray(ray_origin, dtype=float), np.asarray(ray_direction, dtype=float)
        d = d / np.linalg.norm(d)
        ref = self.start if self.start is not None else o + d
        point = o + max(float((ref - o) @ d), 0.0) * d
        self.set_start(point)
        return point

    @property
    def speed(self) -> float:
        return self._speed

    @speed.setter
    def speed(self, value: float) -> None:
        self._speed = in_range(value, SPEED_RANGE, "the playback speed", " (times real time)")

    def request(self, **options: Any) -> Future:
        """Queue :meth:`reproduce` on the reproduction thread (what the button does); the
        future's result is the new index, or None after an error (then in :attr:`error`)."""
        return self._submit("Reproduce", lambda: self.reproduce(**options))

    def reproduce(self, *, controller: str | None = None, dmp: bool | None = None, play: bool = True) -> int:
        """Reproduce from the start point with the robot as it stands
        (:mod:`teach_app.learning.reproduction`); returns the new index. Raises ``ValueError``
        saying what to do when there is no model or no start point."""
        app = self.app
        controller = controller or self.controller
        dmp = self.show_dmp if dmp is None else dmp
        if self.start is None:
            raise ValueError("no start point: drag the start gizmo")
        with self._lock:
            models = app.modeling.models()
            session, robot = app.session, app.robot
            rig = self._rig(robot)
            request = reproduction.prepare(session, rig, self.start, models=models, q_now=app.q,
                                           controller=None if controller == "auto" else controller)
        with self._ik_lock:
            item = reproduction.roll_out(request, rig)
        if dmp:
            frame = next(iter(request.models))
            item.dmp_x = reproduction.dmp_positions(session, frame, request.poses[frame], request.start, item.n - 1,
                                                    request.models[frame].n_states)
        with self._lock:
            i = len(self.items)
            try:
                reproduction.keep(session, item, taken=[it.name for it in self.items])
            except SessionError as exc:
                self.error = f"Reproduction not stored in the session: {exc}"
            self.items.append(item)
            self._draw(i)
        self.current = i
        self._listeners.emit(PlaybackEvent.LIST)
        if play:
            self.play(i, from_start=True)
        app.session_changed()  # after play(): whoever saw the line drawn may wait for the playback
        return i

    def play(self, i: int | None = None, *, from_start: bool = False) -> None:
        """Play reproduction ``i`` (default the current one) on the robot."""
        if i is not None:
            if not 0 <= i < len(self.items):
                raise ValueError(f"there is no reproduction {i}; there are {len(self.items)}")
            if i != self.current:
                from_start = True
            self.current = i
        if self.current is None:
            raise ValueError("no reproduction yet: press Reproduce")
        item = self.items[self.current]
        with self._cond:
            if from_start or self.k >= item.n - 1:
                self.k = 0
                self.played = []
            self._playing = True
            self._cond.notify_all()
        gizmo = self._effector_gizmo(item)
        if gizmo is not None:
            self.app.intercept_gizmo(gizmo, self._on_push)
        self._listeners.emit(PlaybackEvent.STATE)

    def pause(self) -> None:
        with self._cond:
            self._playing = False
            self._cond.notify_all()
        self._release()
        self._listeners.emit(PlaybackEvent.STATE)

    @property
    def playing(self) -> bool:
        return self._playing

    def seek(self, seconds: float) -> None:
        """Show the current reproduction at time ``seconds`` (paused or playing)."""
        if self.current is None:
            return
        item = self.items[self.current]
        with self._cond:
            self.k = int(np.clip(round(seconds / (item.t[1] - item.t[0])), 0, item.n - 1))
            self._cond.notify_all()
        if not self._playing:
            k = self.k
            self._submit("Seek", lambda: self._show(item, k))

    def wait_played(self, timeout: float = 30.0) -> bool:
        """Wait until playback stops (tests, scripts)."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._playing, timeout)

    def csv_bytes(self, i: int) -> bytes:
        """Reproduction ``i``'s joint trajectory as CSV (``time,<joint>...``; s, rad)."""
        item = self.items[i]
        missing = np.flatnonzero(~item.q_valid)
        if missing.size:
            self._solve(item, int(missing[0]), item.n, None)
        return item.csv_bytes()

    def export(self, i: int, send: Callable[[str, bytes], None]) -> Future:
        """Queue ``send(file_name, csv_bytes)`` of reproduction ``i`` (what the button does); a
        failure is reported in :attr:`error`."""
        name = export_name(self.items[i].name)
        return self._submit("Export", lambda: send(name, self.csv_bytes(i)))

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._playing = False
            self._cond.notify_all()
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._player.join(timeout=5)

    # -- internals -------------------------------------------------------------------------
    def _submit(self, what: str, job: Callable[[], Any]) -> Future:
        """Queue ``job`` on the reproduction thread; its error, if any, goes to :attr:`error`
        and a STATE update (the future's result is then None)."""
        def guarded() -> Any:
            self.error = None
            try:
                return job()
            except Exception as exc:  # the thread goes on; the panel says what happened
                if not isinstance(exc, ValueError):  # ValueErrors say what to do; others are bugs
                    traceback.print_exc()
                self.error = f"{what} failed: {exc}"
                self._listeners.emit(PlaybackEvent.STATE)
                return None

        return self._executor.submit(guarded)

    def _rig(self, robot: str) -> Rig:
        if robot not in self._rigs:
            self._rigs[robot] = load_rig(robot)
        return self._rigs[robot]

    def _solve(self, item: Played, k0: int, k1: int, q0: dict[str, float] | None) -> None:
        with self._ik_lock:
            item.solve(self._rig(self.app.robot), k0, k1, q0)

    def _draw(self, i: int, *, dmp: bool = True) -> None:
        item = self.items[i]
        self._lines.draw(i, item.positions, item.dmp_x if dmp else None)

    def _effector_gizmo(self, item: Played) -> str | None:
        handle = self.app.scene.effector_gizmos.get(item.effector) if self.app.scene else None
        return None if handle is None else handle.name

    def _release(self) -> None:
        if self.current is not None and self.current < len(self.items):
            name = self._effector_gizmo(self.items[self.current])
            if name is not None:
                self.app.intercept_gizmo(name, None)

    def _on_push(self, ev: GizmoEvent) -> None:
        """The hand's gizmo while a reproduction plays (drag worker, app lock held)."""
        if ev.phase is Phase.START:
            self._dragging = True
        elif ev.phase is Phase.UPDATE:
            with self._cond:
                self._push = np.array(ev.position, dtype=float)
        else:
            self._dragging = False
            if not self._playing:
                self.app.show_joints(self.app.q)

    def _apply_push(self, i: int, item: Played, k: int) -> None:
        """Add the pending push at step ``k`` and continue from there (rollout from the start
        with every push so far; its past is unchanged)."""
        with self._cond:
            push, self._push = self._push, None
        if push is None or item.reproducer is None:
            return
        n = item.n
        with self._cond:  # seek() reads the length from other threads
            item.push(k, push)
        self._draw(i, dmp=False)
        if item.n != n:
            self._listeners.emit(PlaybackEvent.LIST)  # the time slider's range follows the new length

    def _stale(self, item: Played) -> bool:
        """True when ``item`` is no longer listed (another session or robot is shown)."""
        return not any(it is item for it in self.items)

    def _show(self, item: Played, k: int) -> None:
        """Step ``k`` of ``item`` on the robot, solving its IK if needed; nothing once the
        item is stale (a switch of session or robot cleared the list meanwhile)."""
        if self._stale(item):
            return
        if not item.q_valid[k]:
            self._solve(item, k, k + 1, None if k > 0 and item.q_valid[k - 1] else dict(self.app.q))
        q = dict(zip(item.joint_names, item.q[k]))
        with self.app._lock:  # a switch clears the list under this lock: never another robot's joints
            if self._stale(item):
                return
            self.app.show_joints(q, snap=not self._dragging)
        self.played.append((k, item.q[k].copy(), item.x[k, :3].copy()))
        if item.h is not None:
            self.app.modeling.highlight(int(np.argmax(item.h[k])))

    def _play_loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._playing or self._closed)
                if self._closed:
                    return
                i, k = self.current, self.k
            try:
                self._play_step(i, k)
            except Exception as exc:  # the player must survive; say what happened
                stale = i is None or i >= len(self.items)
                if not stale:  # a step of a reproduction the switch removed: nothing to say
                    traceback.print_exc()
                    self.error = f"playback stopped: {exc}"
                self._stop()

    def _play_step(self, i: int, k: int) -> None:
        """Show step ``k`` of reproduction ``i`` (after the pending push), wait for the next
        step's time; at the end, tidy up and stop."""
        item = self.items[i]
        t0 = time.perf_counter()
        if self._stale(item):
            self._stop()
            return
        self._apply_push(i, item, k)
        self._show(item, k)
        now = time.perf_counter()
        if now - self._last_emit > 0.1:
            self._last_emit = now
            self._listeners.emit(PlaybackEvent.TIME)
        with self._cond:
            if self.k == k:  # not moved by a seek meanwhile
                self.k = k + 1
            finished = self.k >= item.n
            if finished:
                self.k = item.n - 1
            else:
                step = float(item.t[1] - item.t[0])
                self._cond.wait(max(0.0, t0 + step / self._speed - time.perf_counter()))
        if finished:  # tidy up first: whoever waits for the end sees the final state
            self.app.modeling.highlight(None, wait=True)
            try:
                with self._lock:
                    reproduction.update_stored(self.app.session, item)
                self.app.session_changed()
            except SessionError as exc:  # played, but the session keeps it as first made
                self.error = f"the pushed reproduction is not stored in the session: {exc}"
            self._listeners.emit(PlaybackEvent.TIME)
            self._stop()

    def _stop(self) -> None:
        """Playback stops: the hand's gizmo goes back to the app, then waiters wake up."""
        self._release()
        with self._cond:
            self._playing = False
            self._cond.notify_all()
        self._listeners.emit(PlaybackEvent.STATE)

    def _on_app_change(self) -> None:
        app = self.app
        if app.scene is None:
            return
        if id(app.session) != self._session_id:
            self._session_id = id(app.session)
            self.pause()
            self._lines.clear()
            self.current = None
            self.start_moved = False
            self.items = reproduction.stored_items(app.session, list(self._rig(app.session.robot).joint_names))
            for i in range(len(self.items)):
                self._draw(i)
            self._listeners.emit(PlaybackEvent.LIST)
        if self._gizmo is None:
            self._gizmo = add_start_gizmo(app.server)
            app.add_gizmo(self._gizmo, self._on_start_gizmo)
        if not self.start_moved:
            self._place_start()

    @property
    def start_gizmo(self) -> Any:
        """The ``/gizmos/start`` handle (None before the first session is shown)."""
        return self._gizmo

    def _place_start(self) -> None:
        """The start gizmo at the demonstrations' mean start point, moved a little to where it and
        the other gizmos can all be grabbed (until the user moves it; ``gizmo_layout.place_start``)."""
        start = reproduction.default_start(self.app.session)
        layout = getattr(self.app, "gizmos", None)
        if start is not None and layout is not None:
            # Placed again only when the mean start or a gizmo moved (it may solve a few IKs).
            key = (self.app.robot, start.round(6).tobytes(),
                   tuple(np.asarray(h.position).round(6).tobytes() for n, h in sorted(layout.handles().items())
                         if n != "/gizmos/start"))
            if self._placed is None or self._placed[0] != key:
                self._placed = (key, layout.start_point(start, self._reachable))
            start = self._placed[1].copy()
        if start is not None:
            self.start = start
        elif self.start is None and self.app.reached:
            self.start = next(iter(self.app.reached.values()))[:3, 3].copy()
        if self.start is not None:
            self._gizmo.position = self.start

    def _reachable(self, point: np.ndarray) -> bool:
        """Whether the session's effector reaches ``point (3,)`` within 1 mm from the ready pose
        (this class's own rig: the drag worker's is never shared)."""
        app = self.app
        session = app.session
        try:
            effector = frame_effector(session, session_frames(session)[0])
        except (ValueError, IndexError):
            return True
        rig = self._rig(session.robot)
        if effector not in rig.effector_specs:
            return True
        with self._ik_lock:
            result = rig.solve({effector: np.asarray(point, dtype=float)}, rig.ready_q, restarts=2)
            return bool(result.errors[effector] < 1e-3)

    def _on_start_gizmo(self, ev: GizmoEvent) -> None:  # drag worker: store only
        if ev.phase is not Phase.START:
            self.start = np.array(ev.position, dtype=float)
            self.start_moved = True

def export_name(name: str) -> str:
    """The CSV file name of reproduction ``name``: letters, digits, ``_`` and ``-`` only."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") + ".csv"

