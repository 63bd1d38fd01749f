"""The teaching server: one viser server, one robot, one session, every user action a method
of the app or of one of its components (:mod:`~teach_app.server.demonstrating`,
:mod:`~teach_app.server.modeling`, :mod:`~teach_app.server.reproducing`).

The panels (``teach_app.server.panels``) only call these methods, so a script or a test can do
everything a person does in the page::

    app = TeachingServer(port=0, robot="wam", new=True, sessions_dir=tmp)
    app.drag_effector("racket", path)          # the same IK + recording as a browser drag
    app.save_session("my_strokes")
    app.close()

Threads: gizmo events are stamped in viser's event loop and handled in order by one
:class:`~teach_app.server.drags.EventWorker`; GUI callbacks run in viser's thread pool. One
re-entrant lock, given to each component, guards the app state (session, rig, scene, the
robot's joints and reached poses, the recording), so both can call in.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import viser

from teach_app import ROBOTS
from teach_app.learning.reproduction import frame_matrix
from teach_app.poses import matrix_to_pose, pose_to_matrix
from teach_app.robot import Rig, load_rig
from teach_app.server.demonstrating import Demonstrating
from teach_app.server.drags import EventWorker, GizmoEvent
from teach_app.server.guards import protect
from teach_app.server.gizmo_layout import GizmoLayout
from teach_app.server.modeling import Modeling
from teach_app.server.panels import default_panels
from teach_app.server.reproducing import Reproducing
from teach_app.server.scene import RigScene, build_scene, draw_demonstrations, frame_camera, set_pose
from teach_app.server.store import SaveConflict, SessionStore
from teach_app.session import MAX_UPLOAD_BYTES, Session, SessionError



class TeachingServer:
    """The teaching app.

    Args:
        host, port: where to listen; a busy port moves to the next free one (see :attr:`port`);
            ``port=0`` picks a free ephemeral port.
        robot: one of :data:`teach_app.ROBOTS`; default the session's robot, else the first.
        session: a session file to open; default the robot's example session.
        new: start with an empty session instead of the example.
        sessions_dir: where sessions are saved, listed and autosaved (default the per-user folder,
            :func:`teach_app.resources.default_sessions_dir`; never the shipped examples' folder).
        dt: step of recorded demonstrations, seconds.
        verbose: let viser print its banner and connection log.
        allow_origins: web page origins (``http://host:port``, or ``"*"``) allowed to connect
            besides this server's own page (see :mod:`teach_app.server.guards`).

    Components (each gets the app and the app-state lock that guards ``session``, ``rig``,
    ``scene``, ``q`` and ``reached``): :attr:`demonstrating` (drags, IK, recording),
    :attr:`modeling` (the background fit and the model in the scene), :attr:`reproducing`
    (reproductions and their playback); :attr:`panels` only call the app's and the
    components' methods.
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8080, robot: str | None = None,
                 session: str | Path | None = None, new: bool = False,
                 sessions_dir: str | Path | None = None, dt: float = 0.01, verbose: bool = False,
                 allow_origins: Sequence[str] = ()) -> None:
        if robot is not None and robot not in ROBOTS:
            raise ValueError(f"robot must be one of {ROBOTS}, not {robot!r}")
        self.store = SessionStore(sessions_dir)
        self.new = bool(new)
        self._lock = threading.RLock()
        self._listeners: list[Callable[[], None]] = []
        self._extra_gizmos: dict[str, Callable[[GizmoEvent], None]] = {}
        self._rigs: dict[str, Rig] = {}
        # robot -> the session to show when the person comes back to that robot: the one left
        # (nothing unsaved), or the file of one whose unsaved changes were discarded.
        self._returns: dict[str, Session | Path] = {}
        self._deleted: list[tuple[int, int, Any]] = []  # (id of the session, index, demonstration)
        self.status = "Drag the gizmo at the robot's hand to demonstrate."
        self.rig: Rig | None = None
        self.scene: RigScene | None = None
        self.session: Session | None = None
        self.q: dict[str, float] = {}
        self.reached: dict[str, np.ndarray] = {}
        # The session first: a file that cannot be opened stops us before anything is served.
        if session is not None:
            opened = self.store.load(Path(session))
            if robot is not None and opened.robot != robot:
                raise SessionError(f"{session} is a {opened.robot} session, not {robot}; drop --robot or "
                                   "pick a session of that robot.")
        else:
            opened = self.store.initial(robot or ROBOTS[0], new=self.new)
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        # Only this server's page may connect; only offered values and bounded uploads pass.
        self.guard = protect(self.server, allow_origins=allow_origins, max_upload_bytes=MAX_UPLOAD_BYTES,
                             on_refused=lambda client_id, text: self.notify(text, client_id=client_id, error=True))
        self.server.gui.configure_theme(show_share_button=False, control_width="medium",
                                        titlebar_content=None)
        self.server.scene.set_up_direction("+z")
        self._worker = EventWorker(self._handle_event)
        self.demonstrating = Demonstrating(self, self._lock, self._worker, dt)
        # A closed tab releases its drag and its demonstration (after its last queued events).
        self.server.on_client_disconnect(
            lambda client: self._worker.call(lambda: self.demonstrating.release_client(client.client_id)))
        self.modeling = Modeling(self, self._lock)
        self.reproducing = Reproducing(self, self._lock)
        self.gizmos = GizmoLayout(self)  # after the player: it lays out the start gizmo too
        self.panels = [cls(self) for cls in default_panels()]
        self._open(opened)

    # -- plumbing --------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}"

    @property
    def robot(self) -> str:
        assert self.rig is not None
        return self.rig.name

    def add_panel(self, panel_cls: Callable[[TeachingServer], Any]) -> Any:
        """Add a panel (a class taking the app; it may define ``refresh()``)."""
        panel = panel_cls(self)
        self.panels.append(panel)
        return panel

    def on_change(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` after every change of the app state (session, robot, status)."""
        self._listeners.append(callback)

    def changed(self) -> None:
        """Tell the panels and listeners that the app state changed."""
        for panel in self.panels:
            refresh = getattr(panel, "refresh", None)
            if refresh is not None:
                refresh()
        for cb in self._listeners:
            cb()

    def notify(self, text: str, *, client_id: int | None = None, error: bool = False) -> None:
        """Set the status line and pop a notification (in one tab, or all)."""
        with self._lock:
            self.status = text
        clients = self.server.get_clients()
        targets = [clients[client_id]] if client_id in clients else list(clients.values())
        for client in targets:
            client.add_notification("Error" if error else "teach_app", text, auto_close_seconds=None if error else 4.0,
                                    color="red" if error else None)
        self.changed()

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until every gizmo event received so far has been handled (tests, scripts)."""
        return self._worker.drain(timeout)

    def close(self) -> None:
        """Stop replay and the worker, autosave unsaved work, stop the server."""
        self.demonstrating.stop_replay()
        self.reproducing.close()
        self._worker.stop()
        self.modeling.close()
        with self._lock:
            if self.session is not None and self.session.dirty and self.session.demonstrations:
                try:
                    self.store.autosave(self.session)
                except (SessionError, OSError) as exc:
                    print(f"autosave failed: {exc}")
        self.guard.close()
        self.server.stop()

    def landmark_matrix(self, name: str) -> np.ndarray:
        """``(4, 4)`` current world pose of landmark or model frame ``name`` (moved, or the rig's
        default; the identity for "world")."""
        with self._lock:
            return frame_matrix(self.session, self.rig, name)

    def landmark_poses(self) -> dict[str, np.ndarray]:
        """Landmark name -> ``(7,)`` current world pose (moved, or the rig's default)."""
        with self._lock:
            return {name: matrix_to_pose(self.landmark_matrix(name)) for name in self.rig.landmarks}

    def rig_for(self, robot: str) -> Rig:
        if robot not in self._rigs:
            self._rigs[robot] = load_rig(robot)
        return self._rigs[robot]

    # -- opening sessions and robots -------------------------------------------------------
    def _open(self, session: Session) -> None:
        """Show ``session`` (switching robot and scene if needed)."""
        self.demonstrating.stop_replay()
        with self._lock:
            rig = self.rig_for(session.robot)
            self.demonstrating.reset()
            if session is not self.session:
                self._deleted.clear()  # Undo brings back only the shown session's demonstrations
            self.session = session
            rig.reset(rig.ready_q)
            self.q = rig.q
            self.reached = rig.fk(self.q)
            landmarks = {name: pose_to_matrix(pose) for name, pose in session.landmarks.items()}
            if self.scene is None or self.rig is not rig:
                if self.scene is not None:
                    self.scene.remove()
                self.rig = rig
                self.scene = build_scene(self.server, rig, self.q, landmarks)
                self._bind_gizmos()
                frame_camera(self.server, rig)
                for client in self.server.get_clients().values():
                    frame_camera(client, rig)
            else:
                self.scene.robot.update(self.q)
                self.snap_gizmos()
                for name, handle in self.scene.landmark_gizmos.items():
                    set_pose(handle, landmarks.get(name, rig.landmarks[name].pose))
            draw_demonstrations(self.server, self.scene, session.demonstrations)
        self.changed()

    def _bind_gizmos(self) -> None:
        assert self.scene is not None
        for handle in [*self.scene.effector_gizmos.values(), *self.scene.landmark_gizmos.values()]:
            self._worker.bind(handle)

    def add_gizmo(self, handle: viser.TransformControlsHandle, handler: Callable[[GizmoEvent], None]) -> None:
        """Route a panel's own gizmo (e.g. a reproduction's start point) through the drag worker:
        ``handler(event)`` then runs for each of its events, in order, under the app lock."""
        self._extra_gizmos[handle.name] = handler
        self._worker.bind(handle)

    def intercept_gizmo(self, name: str, handler: Callable[[GizmoEvent], None] | None) -> None:
        """Send the events of an existing gizmo (e.g. the hand's, to push a playing
        reproduction) to ``handler`` instead of the app; ``None`` gives them back."""
        with self._lock:
            if handler is None:
                self._extra_gizmos.pop(name, None)
            else:
                self._extra_gizmos[name] = handler

    def _handle_event(self, ev: GizmoEvent) -> None:
        """The drag worker's handler: a routed gizmo's handler, else :attr:`demonstrating`."""
        with self._lock:
            extra = self._extra_gizmos.get(ev.name)
            if extra is not None:
                extra(ev)
            else:
                self.demonstrating.handle(ev)

    def snap_gizmos(self) -> None:
        """Put every effector gizmo at the pose the robot reached, every landmark gizmo at its pose."""
        with self._lock, self.server.atomic():
            for effector, handle in self.scene.effector_gizmos.items():
                set_pose(handle, self.reached[effector])
            for name, handle in self.scene.landmark_gizmos.items():
                set_pose(handle, self.landmark_matrix(name))

    def reset_view(self, client: viser.ClientHandle | None = None) -> None:
        """Point ``client``'s camera (default: every tab's, and the initial one) at the robot
        as when the page opened."""
        with self._lock:
            rig = self.rig
        targets = [client] if client is not None else [self.server, *self.server.get_clients().values()]
        for target in targets:
            frame_camera(target, rig)

    def show_joints(self, q: dict[str, float], *, snap: bool = True) -> None:
        """Put the robot at joint angles ``q`` (the IK continues from there); ``snap`` moves
        the effector gizmos to the reached poses."""
        with self._lock:
            self.q = dict(q)
            self.scene.robot.update(self.q)
            if snap:
                self.rig.reset(self.q)
                self.reached = self.rig.fk(self.q)
                self.snap_gizmos()

    def select_robot(self, robot: str, *, discard: bool = False) -> bool:
        """Switch to ``robot`` and its own session: the one shown when the person left that
        robot (reloaded from its file if its unsaved changes were discarded), else the robot's
        example (or an empty session with ``new``). The scene and the panels show only it.

        Returns False, changing nothing, when the current session has unsaved changes and
        ``discard`` is False (the page then asks the user).
        """
        if robot not in ROBOTS:
            raise ValueError(f"robot must be one of {ROBOTS}, not {robot!r}")
        with self._lock:
            if robot == self.robot:
                return True
            if self.unsaved and not discard:
                return False
            self._leave(robot, discard=discard)
            self._open(self._session_for(robot))
        self.notify(f"Switched to {robot}: session {self.session_name or '(not saved yet)'}.")
        return True

    def _leave(self, robot: str, *, discard: bool) -> None:
        """Remember the current session for when the person comes back to its robot, before
        showing a session of ``robot`` (lock held)."""
        session = self.session
        if session is None or session.robot == robot:
            return
        if discard and session.dirty:
            own = self.store.file_of(session)
            if own is None:
                self._returns.pop(session.robot, None)
            else:
                self._returns[session.robot] = own
        else:
            self._returns[session.robot] = session

    def _session_for(self, robot: str) -> Session:
        back = self._returns.pop(robot, None)
        if isinstance(back, Session):
            return back
        if isinstance(back, Path):
            try:
                return self.store.load(back)
            except SessionError as exc:
                print(f"teach-app: could not reopen {back}: {exc}")
        return self.store.initial(robot, new=self.new)

    @property
    def unsaved(self) -> bool:
        """True when the session holds changes that no save or autosave has stored: the one
        truth the Session panel and every "unsaved changes" question show."""
        with self._lock:
            return self.session is not None and self.session.dirty

    @property
    def session_name(self) -> str:
        """The session's own name (its file's, without .h5; "" before it has one)."""
        with self._lock:
            return "" if self.session is None else self.store.name_of(self.session)

    def session_changed(self) -> None:
        """The session changed without a user action on it (a fit stored its models, a
        reproduction was added): autosave it when it has its own file, and refresh the panels
        so that they all show the same unsaved state."""
        with self._lock:
            if self.session is not None and self.session.dirty and self.store.file_of(self.session) is not None:
                self.autosave()
        self.changed()

    def new_session(self, *, discard: bool = False) -> bool:
        """Start an empty session for the current robot (False if unsaved changes, unless ``discard``)."""
        with self._lock:
            if self.unsaved and not discard:
                return False
            self._open(self.store.new(self.robot))
        self.notify("New empty session.")
        return True

    # -- demonstrating (the page's and a script's actions; see Demonstrating) ---------------
    def drag_effector(self, effector: str, positions: np.ndarray, wxyz: np.ndarray | None = None, *,
                      interval: float = 0.05, realtime: bool = False) -> None:
        """Drag ``effector`` through ``positions (N, 3)`` as a browser would (one update per
        ``interval`` s); ``realtime`` False stamps the events without waiting."""
        self.demonstrating.drag_effector(effector, positions, wxyz, interval=interval, realtime=realtime)

    def move_landmark(self, name: str, position: Sequence[float], wxyz: Sequence[float] | None = None) -> None:
        """Move landmark ``name`` to ``position (3,)`` (and orientation ``wxyz``)."""
        self.demonstrating.move_landmark(name, position, wxyz)

    @property
    def record_drags(self) -> bool:
        """Each drag of an effector gizmo, start to end, is one demonstration."""
        return self.demonstrating.record_drags

    @property
    def recording(self) -> bool:
        """True while a Start/Stop demonstration is being recorded."""
        return self.demonstrating.recording

    def set_record_drags(self, on: bool) -> None:
        with self._lock:
            self.demonstrating.record_drags = bool(on)
        self.changed()

    # -- the demonstrations list -----------------------------------------------------------
    def rename_demonstration(self, i: int, name: str) -> None:
        with self._lock:
            self.session.rename_demonstration(i, name)
        self.changed()

    def set_demonstration_enabled(self, i: int, enabled: bool) -> None:
        with self._lock:
            self.session.set_enabled(i, enabled)
            draw_demonstrations(self.server, self.scene, self.session.demonstrations)
        self.changed()

    def delete_demonstration(self, i: int) -> None:
        """Delete demonstration ``i`` (at once, autosaved); :meth:`undo_delete` brings it back."""
        with self._lock:
            index = self.session._index(i)
            demo = self.session.remove_demonstration(index)
            self._deleted.append((id(self.session), index, demo))
            draw_demonstrations(self.server, self.scene, self.session.demonstrations)
            self.autosave()
        self.notify(f"Deleted {demo.name}: Undo delete (Demonstrations panel) brings it back.")

    @property
    def undoable(self) -> str | None:
        """The name of the demonstration :meth:`undo_delete` would bring back (None: nothing)."""
        with self._lock:
            last = self._deleted[-1] if self._deleted else None
            return last[2].name if last is not None and last[0] == id(self.session) else None

    def undo_delete(self) -> bool:
        """Put the last deleted demonstration of this session back where it was (the same
        demonstration: data, name, id); False when there is none."""
        with self._lock:
            if self.undoable is None:
                return False
            _, index, demo = self._deleted.pop()
            demos = self.session.demonstrations
            demos.insert(min(index, len(demos)), demo)
            draw_demonstrations(self.server, self.scene, demos)
            self.autosave()
        self.notify(f"Restored {demo.name}.")
        return True

    def replay_demonstration(self, i: int, *, wait: bool = False, speed: float = 1.0) -> None:
        """Play demonstration ``i``'s joint angles on the robot in real time (``speed`` x)."""
        self.demonstrating.replay(i, wait=wait, speed=speed)

    # -- session files ---------------------------------------------------------------------
    def autosave(self) -> None:
        try:
            self.store.autosave(self.session)
        except (SessionError, OSError) as exc:
            self.notify(f"Autosave failed: {exc}", error=True)

    def save_session(self, name: str | None = None, *, replace: bool = False) -> Path:
        """Save atomically to ``sessions_dir/<name>.h5`` (default: the session's own file).

        Raises :class:`~teach_app.server.store.SaveConflict` (a ``ValueError``; nothing is
        written) when that file holds another session -- another robot's, or another session
        of this robot -- unless ``replace`` (the page asks first); ``ValueError`` for a bad name.
        """
        with self._lock:
            path = self.store.save(self.session, name, replace=replace)
        self.notify(f"Saved {path.name}.")
        return path

    def save_conflict(self, name: str | None = None) -> SaveConflict | None:
        """Why saving as ``name`` would need the person's yes (None: it would not)."""
        with self._lock:
            return self.store.conflict(self.session, self.store.target(self.session, name))

    def session_bytes(self) -> bytes:
        """The session as .h5 file bytes (what "Download session" sends)."""
        with self._lock:
            return self.store.to_bytes(self.session)

    def download_session(self, client: viser.ClientHandle) -> None:
        client.send_file_download(self.store.download_name(self.session), self.session_bytes())

    def load_session_bytes(self, data: bytes, filename: str = "upload.h5", *, client_id: int | None = None,
                           discard: bool = True) -> bool:
        """Open an uploaded session; a bad file leaves the current one untouched and shows why."""
        return self._replace_session(lambda: self.store.from_bytes(data, filename), f"load {filename}", client_id,
                                     discard)

    def open_session(self, name_or_path: str | Path, *, discard: bool = True, client_id: int | None = None) -> bool:
        """Open a saved session (a name in the sessions folder, or a path)."""
        return self._replace_session(lambda: self.store.load(name_or_path), f"open {Path(str(name_or_path)).name}",
                                     client_id, discard)

    def open_saved_session(self, name: str, *, discard: bool = True, client_id: int | None = None) -> bool:
        """Open the session listed as ``name`` in the sessions folder (what the page's "Open
        session" does; a name that is not listed now, or a path, is refused)."""
        return self._replace_session(lambda: self.store.load_listed(name), f"open {str(name)[:100]}",
                                     client_id, discard)

    def _replace_session(self, read: Callable[[], Session], what: str, client_id: int | None, discard: bool) -> bool:
        try:
            session = read()
        except SessionError as exc:
            self.notify(f"Could not {what}: {exc}", client_id=client_id, error=True)
            return False
        with self._lock:
            if self.unsaved and not discard:
                return False
            self._leave(session.robot, discard=discard)
            self._returns.pop(session.robot, None)
            self._open(session)
        self.notify(f"Done: {what} ({len(session.demonstrations)} demonstrations).")
        return True

    def saved_sessions(self) -> list[str]:
        return self.store.list()
