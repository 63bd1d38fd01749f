"""Auto-fit and the model in the scene: the app's :class:`~teach_app.learning.Learner`, the
fitted models (stored in the session) and their ``/model/<frame>/gaussians`` ellipsoids.

Whenever the enabled demonstrations (or the K settings) change, the session goes to the
learner (a spawn process, so drags keep their latency); a newer submission supersedes a
running fit. Results come back on the learner's thread and are handed to this module's own
worker, which stores them (``session.set_model``) and draws them; nothing here runs in a viser
callback. The highlight of the active state (asked for by the player thread) runs on that
worker too, so the ellipsoid nodes are only ever replaced and changed there.

Opening a session shows what was saved: its stored models, and their way of choosing K (by
BIC or fixed), their K and whether they learned the orientation become the panel's settings,
so nothing is refitted until the person changes a setting or the demonstrations. A session
without models starts from the robot's defaults (the ``[learning]`` table of its rig.toml,
the same ``teach-app fit`` uses). The previous session's ellipsoids go at once.

Lock order: the app lock may be held while submitting (which takes the learner's lock); the
learner's callbacks only queue work, so they never wait for the app lock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from teach_app.learning.fitting import store_results
from teach_app.learning import FitResult, Learner
from teach_app.learning.reproduction import stored_models
from teach_app.model import CANDIDATES
from teach_app.model.selection import CRITERIA, DEFAULT_CRITERION
from teach_app.robot.config import load_rig_config
from teach_app.server.drags import EventWorker
from teach_app.server.events import Listeners, ModelEvent
from teach_app.server.guards import markdown_text
from teach_app.server.scene import ModelView
from teach_app.learning.landmark_models import (
    DEFAULT_FUSION, PER_FRAME, TP_HMM, check_fusion_name, is_tp, task_frames, tp_model,
)
from teach_app.learning.training_data import WORLD, session_frames
from teach_app.session.model_settings import TP_DEFAULT_K

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer



class Modeling:
    """The app's learning state.

    Attributes:
        by_bic: choose K automatically, by ``criterion`` (else ``n_states``; the name is the
            paper's way, kept for scripts).
        criterion: how K is chosen (:mod:`teach_app.model.selection`; "bic" is the paper's).
        n_states: the "States" slider's K.
        orientation: learn the effector's orientation too (rotation vectors, P = 6).
        fusion: how landmark frames are learned: "tp-hmm" (one task-parameterized HMM, the
            default; K its default of 10 while K is "chosen") or "per-frame" (the paper's).
        hmm_options: extra :data:`teach_app.learning.HMM_OPTIONS` for every fit (e.g. ``max_iter``).
        results: ``{frame: FitResult}`` shown now (may be a provisional preview).
        final: the shown results are the final ones for the current demonstrations.
        progress: the last progress dict of the running fit (None when idle).
        message: a line for the panel (what is fitted, or why there is no model).
    """

    def __init__(self, app: TeachingServer, lock: threading.RLock) -> None:
        self.app = app
        self._lock = lock  # the app state's: the session is read and its models replaced under it
        self.by_bic = True
        self.criterion = DEFAULT_CRITERION
        self.n_states = 5
        self.orientation = False
        self.fusion = DEFAULT_FUSION
        self.hmm_options: dict[str, Any] = {}
        self.results: dict[str, FitResult] = {}
        self.final = False
        self.progress: dict[str, Any] | None = None
        self.message = "No model yet: record demonstrations."
        self.active_state: int | None = None
        self.candidates: tuple[int, ...] = CANDIDATES
        self._learner: Learner | None = None
        self._session_id: int | None = None  # id() of the session whose settings are adopted
        self._key: tuple | None = None
        self._placed: dict[str, np.ndarray] = {}  # the layout the frame nodes were last placed at
        self._job = 0
        self._listeners: Listeners[ModelEvent] = Listeners()
        self.view = ModelView(app.server)
        self._done = threading.Condition()
        self._worker = EventWorker(lambda ev: None, name="teach-model")
        app.on_change(self._on_app_change)

    # -- public API ------------------------------------------------------------------------
    def on_update(self, callback: Callable[[ModelEvent], None]) -> None:
        """``callback(event)`` after a change (:class:`~teach_app.server.events.ModelEvent`)."""
        self._listeners.add(callback)

    def fit(self, *, force: bool = True) -> int | None:
        """Submit the enabled demonstrations to the learner (``force`` even if unchanged).
        Returns the job id, or None when there is nothing to fit (or nothing changed)."""
        app = self.app
        with self._lock:
            session = app.session
            if session is None:
                return None
            if id(session) != self._session_id:
                self._open(session)
            key = self._data_key()
            if not force and key == self._key:
                return None
            self._key = key
            if not session.enabled_demonstrations():
                self._show({}, final=True, message="No model yet: record demonstrations (or enable some).")
                return None
            settings: dict[str, Any] = {"n_states": None if self.by_bic else int(self.n_states),
                                        "candidates": list(self.candidates), "orientation": self.orientation,
                                        "criterion": self.criterion, "fusion": self.fusion, **self.hmm_options}
            shown = next((r for r in self.results.values() if r.ok), None)
            if self.by_bic and shown is not None:
                settings["preview_states"] = shown.n_states  # a quick model while BIC searches
            if self._learner is None:
                self._learner = Learner(on_progress=self._on_progress, on_result=self._on_result)
            self.final = False
            self.progress = {"fraction": 0.0, "phase": "bic" if self.by_bic else "em"}
            self._job = self._learner.submit(session, settings)
        self._listeners.emit(ModelEvent.PROGRESS)
        return self._job

    def set_k(self, *, by_bic: bool | None = None, n_states: int | None = None,
              orientation: bool | None = None, fusion: str | None = None) -> None:
        """Change how K is chosen (or whether the orientation is learned, or how landmark frames
        are fused); refits when that changes the model."""
        if fusion is not None:
            self.fusion = check_fusion_name(fusion)
        if orientation is not None:
            self.orientation = bool(orientation)
        if by_bic is not None:
            self.by_bic = bool(by_bic)
        if n_states is not None:
            if not 1 <= int(n_states) <= max(CANDIDATES):
                raise ValueError(f"the number of states must be 1 to {max(CANDIDATES)}, not {n_states}")
            self.n_states = int(n_states)
        self.fit(force=False)

    def wait(self, timeout: float = 30.0) -> bool:
        """Wait until the shown models are final for the current data (tests, scripts). Data
        not yet handed to the learner (a recording drawn before its notice has reached this
        component) is handed over first, so the wait never ends on the previous data's model."""
        self.fit(force=False)
        with self._done:
            ok = self._done.wait_for(lambda: self.final, timeout)
        return ok and self._worker.drain(timeout)

    def models(self) -> dict[str, FitResult]:
        """The frames that have a model, ``{frame: FitResult}``."""
        return {f: r for f, r in self.results.items() if r.ok}

    def follow(self, frame: str, pose: np.ndarray) -> None:
        """Move ``frame``'s ellipsoids to ``pose (4, 4)`` while its landmark is dragged (the
        drag worker calls this; only the parent frame node moves -- an orientation and a
        position message -- the ellipsoids are its children)."""
        self.view.place(frame, pose)

    def highlight(self, state: int | None, *, wait: bool = False) -> None:
        """Light up ``state`` of the first frame's ellipsoids and graph (None: all plain), on
        the modeling worker; ``wait`` until it is done (at most 5 s). Never call it with
        ``wait`` from the modeling worker itself."""
        self._worker.call(lambda: self._highlight(state))
        if wait:
            self._worker.drain(5.0)

    def close(self) -> None:
        if self._learner is not None:
            self._learner.shutdown()
        self._worker.stop()

    # -- internals -------------------------------------------------------------------------
    def _highlight(self, state: int | None) -> None:
        if state == self.active_state:
            return
        self.active_state = state
        frames = list(self.models())
        if frames:
            self.view.highlight(frames[0], self.results[frames[0]].n_states, state)
        self._listeners.emit(ModelEvent.HIGHLIGHT)

    def _data_key(self) -> tuple:
        session = self.app.session
        demos = tuple((d.uid, d.n_samples) for d in session.enabled_demonstrations())
        return (id(session), demos, self.by_bic, self.candidates if self.by_bic else self.n_states,
                self.orientation, self.criterion, self.fusion)

    def _open(self, session: Any) -> None:
        """A session was opened (app lock held): the previous one's models go; the stored
        models' settings (else the robot's defaults) become the settings; stored models fitted
        on exactly the enabled demonstrations are shown as they are, without a fit."""
        self._session_id = id(session)
        if self._learner is not None:
            self._learner.cancel()  # the previous session's fit: never stored in this one
        self.progress = None
        stored = self._stored(session)
        first = next(iter(stored.values()), None)
        chosen = first.settings.get("chosen_by") if first is not None else None
        if first is not None and (chosen in ("fixed", TP_DEFAULT_K) or chosen in CRITERIA):
            self.by_bic = chosen != "fixed"  # K chosen (by the stored criterion, or a TP-HMM's default) or fixed
            self.criterion = chosen if chosen in CRITERIA else load_rig_config(session.robot).learning.criterion
            if len(stored) > 1 and first.frame != WORLD:  # landmark frames: as fused (files before it: per frame)
                self.fusion = first.settings.get("fusion", PER_FRAME)
            self.n_states = int(first.n_states)
            self.orientation = bool(first.settings.get("orientation"))
            ks = first.settings.get("candidates")
            if self.by_bic and isinstance(ks, list) and ks and all(
                    isinstance(k, int) and 1 <= k <= max(CANDIDATES) for k in ks):
                self.candidates = tuple(sorted(set(ks)))
            else:
                self.candidates = CANDIDATES
        else:
            defaults = load_rig_config(session.robot).learning
            self.by_bic, self.orientation, self.candidates = defaults.by_bic, defaults.orientation, CANDIDATES
            self.criterion = defaults.criterion  # rig.toml's states: "auto" is DEFAULT_CRITERION
            self.fusion = defaults.fusion
            if defaults.n_states is not None:
                self.n_states = min(defaults.n_states, max(CANDIDATES))
        names = [d.name for d in session.enabled_demonstrations()]
        frames = session_frames(session)
        adopted = bool(names and frames and set(frames) == set(stored) and all(
            r.settings.get("demonstrations") == names for r in stored.values()))
        shown = {f: stored[f] for f in frames} if adopted else {}
        self._key = self._data_key() if adopted else None
        message = self._describe(shown) if adopted else (
            "Learning the opened session's demonstrations..." if names else "No model yet: record demonstrations.")
        # The drawing goes to the modeling worker (the only thread that touches the ellipsoid
        # nodes); what the app and wait() read is set now.
        self.results = dict(shown)
        with self._done:
            self.final = adopted
        self._listeners.emit(ModelEvent.SETTINGS)  # the panel shows the adopted settings
        self._worker.call(lambda: self._show(shown, final=adopted or not names, message=message))

    @staticmethod
    def _stored(session: Any) -> dict[str, FitResult]:
        """The session's stored models as fit results ({} when one of them cannot be read)."""
        try:
            return stored_models(session)
        except (TypeError, ValueError, KeyError, AttributeError):
            return {}

    def _on_app_change(self) -> None:
        if self.app.session is None or self.app.rig is None:
            return
        self.fit(force=False)
        self._worker.call(self._place_frames)

    def _on_progress(self, job: int, info: dict) -> None:  # learner thread: tiny
        self.progress = info
        self._listeners.emit(ModelEvent.PROGRESS)

    def _on_result(self, job: int, results: dict[str, FitResult]) -> None:  # learner thread: queue only
        self._worker.call(lambda: self._deliver(job, results))

    def _deliver(self, job: int, results: dict[str, FitResult]) -> None:
        provisional = any(r.provisional for r in results.values())
        # Under the app lock: a newer fit (submitted under it) can neither be overtaken by this
        # older job's results nor have its "not final yet" overwritten by them.
        with self._lock:
            if job != self._job:
                return
            if not provisional:
                store_results(self.app.session, results)
            self._show(results, final=not provisional, message=self._describe(results))
        if not provisional:
            self.app.session_changed()  # autosaved with its file; every panel shows the same state

    def _describe(self, results: dict[str, FitResult]) -> str:
        """Markdown for the panel; names, errors and notes (they quote demonstration names and
        files) are shown as text, never as markup."""
        lines = []
        tp = next((r for r in results.values() if r.ok and r.settings.get("fusion") == TP_HMM), None)
        if tp is not None:
            lines.append(f"One task-parameterized HMM over {markdown_text(' + '.join(tp.settings['frames']))} "
                         "(reproduced by LQR tracking, inside the region the demonstrations cover).")
        for frame, r in results.items():
            if r.ok:
                chosen = r.settings.get("chosen_by")
                how = ("the task-parameterized default" if chosen == TP_DEFAULT_K else
                       f"by {markdown_text(str(chosen))}" if chosen not in (None, "fixed") else "fixed")
                lines.append(f"**{markdown_text(frame)}**: K = {r.n_states} ({how}"
                             f"{', preview' if r.provisional else ''}), "
                             f"{len(r.settings.get('demonstrations', []))} demonstrations")
            else:
                lines.append(f"**{markdown_text(frame)}**: no model. {markdown_text(r.error)}")
            lines += [f"- {markdown_text(note)}" for note in r.settings.get("notes", [])]
        return "\n\n".join(lines) or "No model."

    def _show(self, results: dict[str, FitResult], *, final: bool, message: str) -> None:
        self.results = dict(results)
        self.message = message
        self.active_state = None
        shown = next((r for r in results.values() if r.ok), None)
        if final and shown is not None and self.by_bic and self.n_states != shown.n_states:
            self.n_states = int(shown.n_states)  # the "States" slider (disabled) shows the K in use
            self._listeners.emit(ModelEvent.SETTINGS)
        self._draw()
        if final:
            self.progress = None
        with self._done:
            self.final = final
            self._done.notify_all()
        self._listeners.emit(ModelEvent.MODEL)

    def _draw(self) -> None:
        models = self.models()
        self.view.show(models, {f: self.app.landmark_matrix(f) for f in models})

    def _place_frames(self) -> None:
        """Keep each model's frame node on its landmark (after a landmark was moved); a TP-HMM's
        fused states (the panel's graph and poles) follow the landmarks. Runs after every app
        change, so only a layout that differs from the last one placed does anything."""
        poses = {frame: self.app.landmark_matrix(frame) for frame in self.view.frames}
        if poses.keys() == self._placed.keys() and all(np.array_equal(p, self._placed[f]) for f, p in poses.items()):
            return
        self._placed = poses
        for frame, pose in poses.items():
            self.view.place(frame, pose)
        if is_tp(self.models()):
            self._listeners.emit(ModelEvent.LAYOUT)

    def fused(self) -> Any:
        """The shown TP-HMM fused for the landmarks where they are now (a world
        :class:`~teach_app.model.HMM`), or None for per-frame models. Raises ``ValueError``."""
        models = self.models()
        if not is_tp(models):
            return None
        frames, _ = task_frames(models, {f: self.app.landmark_matrix(f) for f in models})
        first = next(iter(models.values())).settings
        return tp_model(models).fuse(frames, first["pos_dims"], first["vel_dims"])
