"""Demonstrating: gizmo events -> IK -> the robot follows -> recorded demonstrations.

The part of :class:`~teach_app.server.app.TeachingServer` that handles drags (a mixin, so
every action stays a method of the one server object). All of it runs on the app's drag
worker (``_handle_event``) or takes the app lock. One drag moves the robot at a time: a drag
from another tab while one is in progress is refused and that tab is told, so two tabs can
never mix their motions into one demonstration.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from teach_app.poses import matrix_to_pose, pose_to_matrix, quat_normalise
from teach_app.recording import DemonstrationRecorder, RecordingError
from teach_app.server.drags import GizmoEvent, Phase
from teach_app.learning.reproduction import frame_matrix
from teach_app.server.scene import set_pose, draw_demonstrations
from teach_app.session import SessionError


class Demonstrating:
    """Drag handling of the teaching server (see the module docstring).

    Uses the app's ``_lock``, ``_worker``, ``rig``, ``scene``, ``session``, ``server``, ``q``,
    ``reached``, ``record_drags``, ``dt``, ``notify``, ``_changed``, ``_autosave`` and
    ``_stop_replay``.
    """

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
            extra = self._extra_gizmos.get(ev.name)
            if extra is not None:
                extra(ev)
                return
            target = self._gizmo(ev.name)
            if target is None:
                return  # A late event for the previous robot's gizmo.
            kind, key = target
            who = (ev.client_id, ev.name)
            if ev.phase is Phase.START:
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
            elif ev.phase is Phase.UPDATE:
                if who in self._rejected or self._drag not in (None, who):
                    return
                if kind == "effector":
                    self._follow(key, ev)
                else:
                    pose = np.concatenate([ev.position, quat_normalise(ev.wxyz)])
                    self.session.set_landmark(key, pose)
                    self.modeling.follow(key, pose_to_matrix(pose))
            else:
                if who in self._rejected:
                    self._rejected.discard(who)
                    if self._drag is None:  # else the running drag's end snaps every tab's gizmo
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
                set_pose(handle, self.reached[effector])
            for name, handle in self.scene.landmark_gizmos.items():
                set_pose(handle, self._landmark_matrix(name))

    def _landmark_matrix(self, name: str) -> np.ndarray:
        return frame_matrix(self.session, self.rig, name)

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
        try:
            demo = self.session.add_demonstration(recording.t, recording.poses, recording.joints,
                                                  self.landmark_poses(), source="drag")
        except SessionError as exc:  # e.g. the session is full; the drag is lost, the session intact
            self.notify(f"Demonstration not added: {exc}", client_id=client_id, error=True)
            return None
        self._autosave()  # Stored before it is shown.
        draw_demonstrations(self.server, self.scene, self.session.demonstrations)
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
        events = [GizmoEvent(Phase.START, name, -1, t0, positions[0], q[0])]
        events += [GizmoEvent(Phase.UPDATE, name, -1, t0 + (i + 1) * interval, p, w) for i, (p, w) in enumerate(zip(positions, q))]
        events.append(GizmoEvent(Phase.END, name, -1, events[-1].t, positions[-1], q[-1]))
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

    def _release_client(self, client_id: int) -> None:
        """A tab closed (runs on the drag worker, after its last events): end its drag and the
        demonstration it was recording, which is stored as Stop demonstration would store it
        (nothing recorded is lost), so the other tabs can drag again."""
        with self._lock:
            self._rejected = {who for who in self._rejected if who[0] != client_id}
            if self._drag is not None and self._drag[0] == client_id:
                self._drag = None
                if self._recording_drag and self._manual_owner is None:
                    self._finish_recording()
                self._recording_drag = False
                self._snap_gizmos()
            if self._manual_owner != client_id:
                return
            self._manual_owner = None
            demo = self._finish_recording()
        self.notify("The tab that was recording a demonstration closed; "
                    + ("its demonstration was stored." if demo is not None else "it had recorded nothing."))

    @property
    def recording(self) -> bool:
        """True while a Start/Stop demonstration is being recorded."""
        return self._manual_owner is not None
