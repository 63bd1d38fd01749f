"""The teaching server: one viser server, one robot, one session, every user action a method.

The panels (``teach_app.server.panels``) only call these methods, so a script or a test can do
everything a person does in the page::

    app = TeachingServer(port=0, robot="wam", new=True, sessions_dir=tmp)
    app.drag_effector("racket", path)          # the same IK + recording as a browser drag
    app.save_session("my_strokes")
    app.close()

Threads: gizmo events are stamped in viser's event loop and handled in order by one
:class:`~teach_app.server.drags.EventWorker`; GUI callbacks run in viser's thread pool. One
re-entrant lock guards the app state (session, rig, recorder), so both can call in.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import viser

from teach_app import SESSIONS_DIR
from teach_app.kinematics import Rig, load_rig
from teach_app.poses import matrix_to_pose, pose_to_matrix, quat_normalise
from teach_app.recording import DemonstrationRecorder, Recording, RecordingError
from teach_app.server.drags import EventWorker, GizmoEvent
from teach_app.server.scene import RigScene, _set_pose, build_scene, draw_demonstrations, frame_camera
from teach_app.server.store import SessionStore
from teach_app.session import Session, SessionError

ROBOTS = ("wam", "hoap3")


class TeachingServer:
    """The teaching app.

    Args:
        host, port: where to listen; a busy port moves to the next free one (see :attr:`port`);
            ``port=0`` picks a free ephemeral port.
        robot: "wam" or "hoap3"; default the session's robot, else "wam".
        session: a session file to open; default the robot's example session.
        new: start with an empty session instead of the example.
        sessions_dir: where sessions are saved, listed and autosaved.
        dt: step of recorded demonstrations, seconds.
        verbose: let viser print its banner and connection log.
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8080, robot: str | None = None,
                 session: str | Path | None = None, new: bool = False,
                 sessions_dir: str | Path = SESSIONS_DIR, dt: float = 0.01, verbose: bool = False) -> None:
        if robot is not None and robot not in ROBOTS:
            raise ValueError(f"robot must be one of {ROBOTS}, not {robot!r}")
        self.store = SessionStore(sessions_dir)
        self.new = bool(new)
        self.dt = float(dt)
        self._lock = threading.RLock()
        self._listeners: list[Callable[[], None]] = []
        self._rigs: dict[str, Rig] = {}
        self.record_drags = True
        self.status = "Drag the gizmo at the robot's hand to demonstrate."
        self.rig: Rig | None = None
        self.scene: RigScene | None = None
        self.session: Session | None = None
        self.q: dict[str, float] = {}
        self.reached: dict[str, np.ndarray] = {}
        self._recorder: DemonstrationRecorder | None = None
        self._recording_drag = False
        self._manual_owner: int | None = None
        self._drag: tuple[int, str] | None = None
        self._rejected: set[tuple[int, str]] = set()
        self._replay_stop = threading.Event()
        self._replay_thread: threading.Thread | None = None
        self.last_recording: Recording | None = None
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.gui.configure_theme(show_share_button=False, control_width="medium",
                                        titlebar_content=None)
        self.server.scene.set_up_direction("+z")
        self._worker = EventWorker(self._handle_event)

        if session is not None:
            opened = self.store.load(Path(session))
            if robot is not None and opened.robot != robot:
                raise SessionError(f"{session} is a {opened.robot} session, not {robot}; drop --robot or "
                                   "pick a session of that robot.")
        else:
            opened = self.store.initial(robot or "wam", new=self.new)
        from teach_app.server.panels import default_panels  # Panels import the app's module.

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

    def _changed(self) -> None:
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
        self._changed()

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until every gizmo event received so far has been handled (tests, scripts)."""
        return self._worker.drain(timeout)

    def close(self) -> None:
        """Stop replay and the worker, autosave unsaved work, stop the server."""
        self._stop_replay()
        self._worker.stop()
        with self._lock:
            if self.session is not None and self.session.dirty and self.session.demonstrations:
                try:
                    self.store.autosave(self.session)
                except (SessionError, OSError) as exc:
                    print(f"autosave failed: {exc}")
        self.server.stop()

    def rig_for(self, robot: str) -> Rig:
        if robot not in self._rigs:
            self._rigs[robot] = load_rig(robot)
        return self._rigs[robot]

    # -- opening sessions and robots -------------------------------------------------------
    def _open(self, session: Session) -> None:
        """Show ``session`` (switching robot and scene if needed)."""
        self._stop_replay()
        with self._lock:
            rig = self.rig_for(session.robot)
            self._recorder, self._manual_owner, self._drag = None, None, None
            self._rejected.clear()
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
                self._snap_gizmos()
                for name, handle in self.scene.landmark_gizmos.items():
                    _set_pose(handle, landmarks.get(name, rig.landmarks[name].pose))
            draw_demonstrations(self.server, self.scene, session.demonstrations)
        self._changed()

    def _bind_gizmos(self) -> None:
        assert self.scene is not None
        for handle in [*self.scene.effector_gizmos.values(), *self.scene.landmark_gizmos.values()]:
            def submit(event: viser.TransformControlsEvent, handle: viser.TransformControlsHandle = handle) -> None:
                self._worker.submit(GizmoEvent(event.phase, handle.name, event.client_id, time.perf_counter(),
                                               np.array(handle.position, dtype=float),
                                               np.array(handle.wxyz, dtype=float)))

            async def on_update(event: viser.TransformControlsEvent, submit=submit) -> None:
                submit(event)  # async: runs in order on viser's loop; never blocks.

            handle.on_update(on_update)

    def select_robot(self, robot: str, *, discard: bool = False) -> bool:
        """Switch to ``robot`` with its own (example or empty) session.

        Returns False, changing nothing, when the current session has unsaved changes and
        ``discard`` is False (the page then asks the user).
        """
        if robot not in ROBOTS:
            raise ValueError(f"robot must be one of {ROBOTS}, not {robot!r}")
        with self._lock:
            if robot == self.robot:
                return True
            if self.session is not None and self.session.dirty and not discard:
                return False
            session = self.store.initial(robot, new=self.new)
            self._open(session)
        self.notify(f"Switched to {robot}.")
        return True

    def new_session(self, *, discard: bool = False) -> bool:
        """Start an empty session for the current robot (False if unsaved changes, unless ``discard``)."""
        with self._lock:
            if self.session is not None and self.session.dirty and not discard:
                return False
            self._open(self.store.new(self.robot))
        self.notify("New empty session.")
        return True

    # -- drags -----------------------------------------------------------------------------
    def _gizmo(self, name: str) -> tuple[str, str] | None:
        """("effector" | "landmark", key) for a current gizmo node name, else None."""
        if self.scene is None:
            return None
        for effector, handle in self.scene.effector_gizmos.items():
            if handle.name == name:
                return "effector", effector
        for landmark, handle in self.scene.landmark_gizmos.items():
            if handle.name == name:
                return "landmark", landmark
        return None

    def _handle_event(self, ev: GizmoEvent) -> None:
        with self._lock:
            target = self._gizmo(ev.name)
            if target is None:
                return  # A late event for the previous robot's gizmo.
            kind, key = target
            who = (ev.client_id, ev.name)
            if ev.phase == "start":
                busy = self._drag is not None and self._drag != who
                foreign_demo = kind == "effector" and self._manual_owner not in (None, ev.client_id)
                if busy or foreign_demo:
                    self._rejected.add(who)
                    self.notify("Another tab is " + ("dragging" if busy else "recording a demonstration")
                                + ": wait until it is done.", client_id=ev.client_id, error=True)
                    return
                self._drag = who
                self._stop_replay()
                if kind == "effector":
                    self._begin_segment(ev.t)
            elif ev.phase == "update":
                if who in self._rejected or self._drag not in (None, who):
                    return
                if kind == "effector":
                    self._follow(key, ev)
                else:
                    self.session.set_landmark(key, np.concatenate([ev.position, quat_normalise(ev.wxyz)]))
            else:
                if who in self._rejected:
                    self._rejected.discard(who)
                    self._snap_gizmos()
                    return
                if self._drag == who:
                    self._drag = None
                if kind == "effector":
                    self._snap_gizmos()
                    if self._recording_drag and self._manual_owner is None:
                        self._finish_recording(ev.client_id)
                    self._recording_drag = False
                self._changed()

    def _begin_segment(self, t: float) -> None:
        self._recording_drag = self.record_drags or self._manual_owner is not None
        if not self._recording_drag:
            return
        if self._recorder is None:
            self._recorder = DemonstrationRecorder(dt=self.dt)
        self._recorder.begin_segment()
        self._recorder.add(t, self._reached_poses(), self.q)

    def _follow(self, effector: str, ev: GizmoEvent) -> None:
        """IK to the gizmo pose; the robot shows (and the recorder gets) the reached pose."""
        assert self.rig is not None and self.scene is not None
        T = pose_to_matrix(np.concatenate([ev.position, quat_normalise(ev.wxyz)]))
        result = self.rig.solve({effector: T})
        self.q, self.reached = result.q, result.poses
        with self.server.atomic():  # All joint frames reach the browser in one message.
            self.scene.robot.update(result.q)
        self.server.flush()  # Send the new joint poses now, not at the next 60 Hz window.
        if self._recording_drag and self._recorder is not None:
            self._recorder.add(ev.t, self._reached_poses(), result.q)

    def _reached_poses(self) -> dict[str, np.ndarray]:
        return {e: matrix_to_pose(T) for e, T in self.reached.items()}

    def _snap_gizmos(self) -> None:
        """Put every effector gizmo at the pose the robot reached, every landmark gizmo at its pose."""
        assert self.scene is not None and self.rig is not None
        with self.server.atomic():
            for effector, handle in self.scene.effector_gizmos.items():
                _set_pose(handle, self.reached[effector])
            for name, handle in self.scene.landmark_gizmos.items():
                _set_pose(handle, self._landmark_matrix(name))

    def _landmark_matrix(self, name: str) -> np.ndarray:
        pose = self.session.landmarks.get(name) if self.session is not None else None
        return pose_to_matrix(pose) if pose is not None else self.rig.landmarks[name].pose

    def landmark_poses(self) -> dict[str, np.ndarray]:
        """Landmark name -> ``(7,)`` current world pose (moved, or the rig's default)."""
        with self._lock:
            return {name: matrix_to_pose(self._landmark_matrix(name)) for name in self.rig.landmarks}

    def _finish_recording(self, client_id: int | None = None) -> Any:
        recorder, self._recorder = self._recorder, None
        if recorder is None:
            return None
        try:
            recording = recorder.finish()
        except RecordingError as exc:
            self.notify(str(exc), client_id=client_id)
            return None
        self.last_recording = recording
        demo = self.session.add_demonstration(recording.t, recording.poses, recording.joints,
                                              self.landmark_poses(), source="drag")
        draw_demonstrations(self.server, self.scene, self.session.demonstrations)
        self._autosave()
        self.notify(f"Recorded {demo.name}: {recording.duration:.2f} s, {len(recording.t)} samples.")
        return demo

    # -- scripted drags (the same path as a browser's) -------------------------------------
    def drag_effector(self, effector: str, positions: np.ndarray, wxyz: np.ndarray | None = None, *,
                      interval: float = 0.05, realtime: bool = False) -> None:
        """Drag ``effector`` through ``positions (N, 3)`` as a browser would (one update per
        ``interval`` s); ``realtime`` False stamps the events without waiting."""
        self._scripted_drag(f"/gizmos/{self.robot}/{effector}", positions, wxyz, interval, realtime)

    def move_landmark(self, name: str, position: Sequence[float], wxyz: Sequence[float] | None = None) -> None:
        """Move landmark ``name`` to ``position (3,)`` (and orientation ``wxyz``)."""
        if name not in self.rig.landmarks:
            raise ValueError(f"{self.robot} has no landmark {name!r}; its landmarks are {sorted(self.rig.landmarks)}")
        self._scripted_drag(f"/landmarks/{name}", np.atleast_2d(position), wxyz, 0.05, False)
        with self._lock:
            self._snap_gizmos()

    def _scripted_drag(self, name: str, positions: np.ndarray, wxyz: Any, interval: float, realtime: bool) -> None:
        positions = np.atleast_2d(np.asarray(positions, dtype=float))
        with self._lock:
            handle = {h.name: h for h in [*self.scene.effector_gizmos.values(), *self.scene.landmark_gizmos.values()]}.get(name)
        if handle is None:
            raise ValueError(f"no gizmo {name!r}")
        q = np.broadcast_to(np.asarray(handle.wxyz if wxyz is None else wxyz, dtype=float), (len(positions), 4))
        t0 = time.perf_counter()
        events = [GizmoEvent("start", name, -1, t0, positions[0], q[0])]
        events += [GizmoEvent("update", name, -1, t0 + (i + 1) * interval, p, w) for i, (p, w) in enumerate(zip(positions, q))]
        events.append(GizmoEvent("end", name, -1, events[-1].t, positions[-1], q[-1]))
        for ev in events:
            if realtime:
                time.sleep(max(0.0, ev.t - time.perf_counter()))
            self._worker.submit(ev)
        self._worker.drain(timeout=30.0)

    # -- demonstrations made of several drags ----------------------------------------------
    def set_record_drags(self, on: bool) -> None:
        with self._lock:
            self.record_drags = bool(on)
        self._changed()

    def start_demonstration(self, client_id: int | None = None) -> bool:
        """Start a demonstration made of the next drags (until :meth:`stop_demonstration`)."""
        with self._lock:
            if self._manual_owner is not None or self._drag is not None:
                self.notify("A demonstration is already being recorded (maybe in another tab).",
                            client_id=client_id, error=True)
                return False
            self._manual_owner = -1 if client_id is None else client_id
            self._recorder = DemonstrationRecorder(dt=self.dt)
        self.notify("Recording: drag the gizmo, as many drags as you like, then Stop demonstration.",
                    client_id=client_id)
        return True

    def stop_demonstration(self, client_id: int | None = None) -> Any:
        """End the demonstration started with :meth:`start_demonstration`; returns it (or None)."""
        self._worker.drain()
        with self._lock:
            if self._manual_owner is None:
                self.notify("No demonstration is being recorded: press Start demonstration first.",
                            client_id=client_id)
                return None
            self._manual_owner = None
            return self._finish_recording(client_id)

    @property
    def recording(self) -> bool:
        """True while a Start/Stop demonstration is being recorded."""
        return self._manual_owner is not None

    # -- the demonstrations list -----------------------------------------------------------
    def rename_demonstration(self, i: int, name: str) -> None:
        with self._lock:
            self.session.rename_demonstration(i, name)
        self._changed()

    def set_demonstration_enabled(self, i: int, enabled: bool) -> None:
        with self._lock:
            self.session.set_enabled(i, enabled)
            draw_demonstrations(self.server, self.scene, self.session.demonstrations)
        self._changed()

    def delete_demonstration(self, i: int) -> None:
        with self._lock:
            demo = self.session.remove_demonstration(i)
            draw_demonstrations(self.server, self.scene, self.session.demonstrations)
            self._autosave()
        self.notify(f"Deleted {demo.name}.")

    def replay_demonstration(self, i: int, *, wait: bool = False, speed: float = 1.0) -> None:
        """Play demonstration ``i``'s joint angles on the robot in real time (``speed`` x)."""
        self._stop_replay()
        with self._lock:
            demo = self.session.demonstrations[self.session._index(i)]
            rig = self.rig
        q = np.stack([demo.joints[j] for j in rig.joint_names], axis=1)  # (T, J)
        step = demo.dt / speed
        stop = self._replay_stop = threading.Event()

        def play() -> None:
            start = time.perf_counter()
            for k in range(len(q)):
                if stop.wait(max(0.0, start + k * step - time.perf_counter())):
                    return
                with self._lock:
                    if stop.is_set():
                        return
                    self.q = rig.q_dict(q[k])
                    self.scene.robot.update(self.q)
            with self._lock:
                if not stop.is_set():
                    self._stop_replay()

        self._replay_thread = threading.Thread(target=play, name="teach-replay", daemon=True)
        self._replay_thread.start()
        if wait:
            self._replay_thread.join()

    @property
    def replaying(self) -> bool:
        thread = self._replay_thread
        return thread is not None and thread.is_alive() and not self._replay_stop.is_set()

    def _stop_replay(self) -> None:
        """Stop a replay; the IK continues from the pose the robot shows."""
        with self._lock:
            self._replay_stop.set()
            if self.rig is not None and self.q:
                self.rig.reset(self.q)
                self.reached = self.rig.fk(self.q)
                self._snap_gizmos()

    # -- session files ---------------------------------------------------------------------
    def _autosave(self) -> None:
        try:
            self.store.autosave(self.session)
        except (SessionError, OSError) as exc:
            self.notify(f"Autosave failed: {exc}", error=True)

    def save_session(self, name: str | None = None) -> Path:
        """Save atomically to ``sessions_dir/<name>.h5`` (default: the current file's name)."""
        with self._lock:
            path = self.store.save(self.session, name)
        self.notify(f"Saved {path.name}.")
        return path

    def session_bytes(self) -> bytes:
        """The session as .h5 file bytes (what "Download session" sends)."""
        with self._lock:
            return self.store.to_bytes(self.session)

    def download_session(self, client: viser.ClientHandle) -> None:
        client.send_file_download(self.store.download_name(self.session), self.session_bytes())

    def load_session_bytes(self, data: bytes, filename: str = "upload.h5", *, client_id: int | None = None,
                           discard: bool = True) -> bool:
        """Open an uploaded session; a bad file leaves the current one untouched and shows why."""
        return self._replace_session(lambda: self.store.from_bytes(data), f"load {filename}", client_id, discard)

    def open_session(self, name_or_path: str | Path, *, discard: bool = True, client_id: int | None = None) -> bool:
        """Open a saved session (a name in the sessions folder, or a path)."""
        return self._replace_session(lambda: self.store.load(name_or_path), f"open {Path(str(name_or_path)).name}",
                                     client_id, discard)

    def _replace_session(self, read: Callable[[], Session], what: str, client_id: int | None, discard: bool) -> bool:
        try:
            session = read()
        except SessionError as exc:
            self.notify(f"Could not {what}: {exc}", client_id=client_id, error=True)
            return False
        with self._lock:
            if self.session is not None and self.session.dirty and not discard:
                return False
            self._open(session)
        self.notify(f"Done: {what} ({len(session.demonstrations)} demonstrations).")
        return True

    def saved_sessions(self) -> list[str]:
        return self.store.list()
