"""Demonstrating: gizmo events -> IK -> the robot follows -> recorded demonstrations; and a
recorded demonstration replayed on the robot.

All of :meth:`Demonstrating.handle` runs on the app's drag worker with the app lock held; the
other methods take the lock themselves. One drag moves the robot at a time: a drag from another
tab while one is in progress is refused and that tab is told, so two tabs can never mix their
motions into one demonstration.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from teach_app.poses import matrix_to_pose, pose_to_matrix, quat_normalise
from teach_app.recording import DemonstrationRecorder, Recording, RecordingError
from teach_app.server.drags import EventWorker, GizmoEvent, Phase
from teach_app.server.scene import draw_demonstrations
from teach_app.session import Demonstration, SessionError

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer


def hand_travel(poses: dict[str, np.ndarray]) -> float:
    """How far the hand got from where it started (m): the largest distance of any effector's
    position from its first one, over ``poses`` effector -> ``(T, 7)``."""
    return max((float(np.max(np.linalg.norm(p[:, :3] - p[0, :3], axis=1))) for p in poses.values()), default=0.0)


class Demonstrating:
    """The drags of the app's effector and landmark gizmos (see the module docstring).

    Args:
        app: the teaching server: this sets its ``q`` and ``reached``, reads its ``session``,
            ``rig``, ``scene`` and ``server``, and calls its ``notify``, ``changed``,
            ``autosave``, ``snap_gizmos``, ``landmark_poses`` and ``modeling.follow``.
        lock: the app-state lock (guards all of the above and this object's state).
        worker: the drag worker that calls :meth:`handle` (scripted drags go through it too).
        dt: step of recorded demonstrations, s.

    Attributes:
        record_drags: each drag of an effector gizmo, start to end, is one demonstration.
        drag: ``(client id, gizmo name)`` of the drag that moves the robot now, or None.
        owner: client id of the Start/Stop demonstration being recorded (-1: a script), or None.
        last_recording: the last demonstration recorded (before it went into the session).
    """

    def __init__(self, app: TeachingServer, lock: threading.RLock, worker: EventWorker, dt: float) -> None:
        self.app = app
        self.dt = float(dt)
        self.record_drags = True
        self.drag: tuple[int, str] | None = None
        self.owner: int | None = None
        self.last_recording: Recording | None = None
        self._lock = lock
        self._worker = worker
        self._recorder: DemonstrationRecorder | None = None
        self._recording_drag = False  # the running drag is being recorded
        self._rejected: set[tuple[int, str]] = set()  # refused drags, until their end
        self._replay_stop = threading.Event()
        self._replay_thread: threading.Thread | None = None

    @property
    def recording(self) -> bool:
        """True while a Start/Stop demonstration is being recorded."""
        return self.owner is not None

    def reset(self) -> None:
        """Forget the drags and recordings in progress (a session or robot was opened)."""
        with self._lock:
            self._recorder, self.owner, self.drag = None, None, None
            self._rejected.clear()

    def release_client(self, client_id: int) -> None:
        """A tab closed (runs on the drag worker, after its last events): end its drag and the
        demonstration it was recording, which is stored as Stop demonstration would store it
        (nothing recorded is lost), so the other tabs can drag again."""
        with self._lock:
            self._rejected = {who for who in self._rejected if who[0] != client_id}
            if self.drag is not None and self.drag[0] == client_id:
                self.drag = None
                if self._recording_drag and self.owner is None:
                    self._finish_recording()
                self._recording_drag = False
                self.app.snap_gizmos()
            if self.owner != client_id:
                return
            self.owner = None
            demo = self._finish_recording()
        self.app.notify("The tab that was recording a demonstration closed; "
                        + ("its demonstration was stored." if demo is not None else "it had recorded nothing."))

    # -- gizmo events (drag worker, app lock held) -----------------------------------------
    def handle(self, ev: GizmoEvent) -> None:
        """One event of an effector or landmark gizmo of the current scene (others: ignored)."""
        target = self._gizmo(ev.name)
        if target is None:
            return  # A late event for the previous robot's gizmo.
        kind, key = target
        app = self.app
        who = (ev.client_id, ev.name)
        if ev.phase is Phase.START:
            busy = self.drag is not None and self.drag != who
            foreign_demo = kind == "effector" and self.owner not in (None, ev.client_id)
            if busy or foreign_demo:
                self._rejected.add(who)
                app.notify("Another tab is " + ("dragging" if busy else "recording a demonstration")
                           + ": wait until it is done.", client_id=ev.client_id, error=True)
                return
            self.drag = who
            self.stop_replay()
            if kind == "effector":
                self._begin_segment(ev.t)
        elif ev.phase is Phase.UPDATE:
            if who in self._rejected or self.drag not in (None, who):
                return
            if kind == "effector":
                self._follow(key, ev)
            else:
                pose = np.concatenate([ev.position, quat_normalise(ev.wxyz)])
                app.session.set_landmark(key, pose)
                app.modeling.follow(key, pose_to_matrix(pose))
        else:
            if who in self._rejected:
                self._rejected.discard(who)
                if self.drag is None:  # else the running drag's end snaps every tab's gizmo
                    app.snap_gizmos()
                return
            if self.drag == who:
                self.drag = None
            if kind == "effector":
                app.snap_gizmos()
                if self._recording_drag and self._recorder is not None:
                    self._recorder.release(ev.t)  # the hold before the release is part of it
                if self._recording_drag and self.owner is None:
                    self._finish_recording(ev.client_id)
                self._recording_drag = False
            app.changed()

    def _gizmo(self, name: str) -> tuple[str, str] | None:
        """("effector" | "landmark", key) for a current gizmo node name, else None."""
        scene = self.app.scene
        if scene is None:
            return None
        for kind, handles in (("effector", scene.effector_gizmos), ("landmark", scene.landmark_gizmos)):
            for key, handle in handles.items():
                if handle.name == name:
                    return kind, key
        return None

    def _begin_segment(self, t: float) -> None:
        self._recording_drag = self.record_drags or self.owner is not None
        if not self._recording_drag:
            return
        if self._recorder is None:
            self._recorder = DemonstrationRecorder(dt=self.dt)
        self._recorder.begin_segment()
        self._recorder.add(t, self._reached_poses(), self.app.q)

    def _follow(self, effector: str, ev: GizmoEvent) -> None:
        """IK to the gizmo pose; the robot shows (and the recorder gets) the reached pose."""
        app = self.app
        T = pose_to_matrix(np.concatenate([ev.position, quat_normalise(ev.wxyz)]))
        result = app.rig.solve({effector: T})
        app.q, app.reached = result.q, result.poses
        with app.server.atomic():  # All joint frames reach the browser in one message.
            app.scene.robot.update(result.q)
        app.server.flush()  # Send the new joint poses now, not at the next 60 Hz window.
        if self._recording_drag and self._recorder is not None:
            self._recorder.add(ev.t, self._reached_poses(), result.q)

    def _reached_poses(self) -> dict[str, np.ndarray]:
        return {e: matrix_to_pose(T) for e, T in self.app.reached.items()}

    def _finish_recording(self, client_id: int | None = None) -> Demonstration | None:
        app = self.app
        recorder, self._recorder = self._recorder, None
        if recorder is None:
            return None
        try:
            recording = recorder.finish()
        except RecordingError as exc:
            app.notify(str(exc), client_id=client_id)
            return None
        moved = hand_travel(recording.poses)
        if moved < recorder.min_travel and not app.modeling.orientation:
            # A grab of a rotation ring: the hand turned in place. Without the orientation
            # learned it would be a demonstration of standing still.
            app.notify(f"Drag not recorded: the hand turned but did not move ({moved * 1000:.1f} mm). Only the "
                        "hand's path is learned now: drag the gizmo's arrows or centre, not its rings (or turn "
                        "on 'Learn orientation' in the Model panel).", client_id=client_id, error=True)
            return None
        self.last_recording = recording
        try:
            demo = app.session.add_demonstration(recording.t, recording.poses, recording.joints,
                                                 app.landmark_poses(), source="drag")
        except SessionError as exc:  # e.g. the session is full; the drag is lost, the session intact
            app.notify(f"Demonstration not added: {exc}", client_id=client_id, error=True)
            return None
        app.autosave()  # Stored before it is shown.
        draw_demonstrations(app.server, app.scene, app.session.demonstrations)
        app.notify(f"Recorded {demo.name}: {recording.duration:.2f} s, {len(recording.t)} samples.")
        return demo

    # -- scripted drags (the same path as a browser's) -------------------------------------
    def drag_effector(self, effector: str, positions: np.ndarray, wxyz: np.ndarray | None = None, *,
                      interval: float = 0.05, realtime: bool = False) -> None:
        """Drag ``effector`` through ``positions (N, 3)`` as a browser would (one update per
        ``interval`` s); ``realtime`` False stamps the events without waiting."""
        self._scripted_drag(f"/gizmos/{self.app.robot}/{effector}", positions, wxyz, interval, realtime)

    def move_landmark(self, name: str, position: Sequence[float], wxyz: Sequence[float] | None = None) -> None:
        """Move landmark ``name`` to ``position (3,)`` (and orientation ``wxyz``)."""
        app = self.app
        if name not in app.rig.landmarks:
            raise ValueError(f"{app.robot} has no landmark {name!r}; its landmarks are {sorted(app.rig.landmarks)}")
        self._scripted_drag(f"/landmarks/{name}", np.atleast_2d(position), wxyz, 0.05, False)
        app.snap_gizmos()

    def _scripted_drag(self, name: str, positions: np.ndarray, wxyz: Any, interval: float, realtime: bool) -> None:
        positions = np.atleast_2d(np.asarray(positions, dtype=float))
        with self._lock:
            scene = self.app.scene
            handle = {h.name: h for h in [*scene.effector_gizmos.values(), *scene.landmark_gizmos.values()]}.get(name)
        if handle is None:
            raise ValueError(f"no gizmo {name!r}")
        q = np.broadcast_to(np.asarray(handle.wxyz if wxyz is None else wxyz, dtype=float), (len(positions), 4))
        t0 = time.perf_counter()
        events = [GizmoEvent(Phase.START, name, -1, t0, positions[0], q[0])]
        events += [GizmoEvent(Phase.UPDATE, name, -1, t0 + (i + 1) * interval, p, w)
                   for i, (p, w) in enumerate(zip(positions, q))]
        events.append(GizmoEvent(Phase.END, name, -1, events[-1].t, positions[-1], q[-1]))
        for ev in events:
            if realtime:
                time.sleep(max(0.0, ev.t - time.perf_counter()))
            self._worker.submit(ev)
        self._worker.drain(timeout=30.0)

    # -- replaying a demonstration ---------------------------------------------------------
    def replay(self, i: int, *, wait: bool = False, speed: float = 1.0) -> None:
        """Play demonstration ``i``'s joint angles on the robot in real time (``speed`` x)."""
        self.stop_replay()
        app = self.app
        with self._lock:
            demo = app.session.demonstrations[app.session._index(i)]
            rig = app.rig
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
                    app.q = rig.q_dict(q[k])
                    app.scene.robot.update(app.q)
            with self._lock:
                if not stop.is_set():
                    self.stop_replay()

        self._replay_thread = threading.Thread(target=play, name="teach-replay", daemon=True)
        self._replay_thread.start()
        if wait:
            self._replay_thread.join()

    @property
    def replaying(self) -> bool:
        """True while a demonstration is replayed."""
        thread = self._replay_thread
        return thread is not None and thread.is_alive() and not self._replay_stop.is_set()

    def stop_replay(self) -> None:
        """Stop a replay; the IK continues from the pose the robot shows."""
        app = self.app
        with self._lock:
            self._replay_stop.set()
            if app.rig is not None and app.q:
                app.rig.reset(app.q)
                app.reached = app.rig.fk(app.q)
                app.snap_gizmos()

    # -- demonstrations made of several drags ----------------------------------------------
    def start(self, client_id: int | None = None) -> bool:
        """Start a demonstration made of the next drags (until :meth:`stop`)."""
        with self._lock:
            if self.owner is not None or self.drag is not None:
                self.app.notify("A demonstration is already being recorded (maybe in another tab).",
                                client_id=client_id, error=True)
                return False
            self.owner = -1 if client_id is None else client_id
            self._recorder = DemonstrationRecorder(dt=self.dt)
        self.app.notify("Recording: drag the gizmo, as many drags as you like, then Stop demonstration.",
                        client_id=client_id)
        return True

    def stop(self, client_id: int | None = None) -> Demonstration | None:
        """End the demonstration started with :meth:`start`; returns it (or None)."""
        self._worker.drain()
        with self._lock:
            if self.owner is None:
                self.app.notify("No demonstration is being recorded: press Start demonstration first.",
                                client_id=client_id)
                return None
            self.owner = None
            return self._finish_recording(client_id)
