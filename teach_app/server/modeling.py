"""Auto-fit and the model in the scene: the app's :class:`~teach_app.learning.Learner`, the
fitted models (stored in the session) and their ``/model/<frame>/gaussians`` ellipsoids.

Whenever the enabled demonstrations (or the K settings) change, the session goes to the
learner (a spawn process, so drags keep their latency); a newer submission supersedes a
running fit. Results come back on the learner's thread and are handed to this module's own
worker, which stores them (``session.set_model``) and draws them; nothing here runs in a viser
callback. The highlight of the active state (asked for by the player thread) runs on that
worker too, so the ellipsoid nodes are only ever replaced and changed there. A session opened with models that match its demonstrations shows them without a fit.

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
from teach_app.model import CANDIDATES
from teach_app.model.selection import DEFAULT_CRITERION
from teach_app.server.drags import EventWorker
from teach_app.server.events import Listeners, ModelEvent
from teach_app.server.guards import markdown_text
from teach_app.server.scene import ModelView
from teach_app.learning.training_data import session_frames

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
        self.hmm_options: dict[str, Any] = {}
        self.results: dict[str, FitResult] = {}
        self.final = False
        self.progress: dict[str, Any] | None = None
        self.message = "No model yet: record demonstrations."
        self.active_state: int | None = None
        self._learner: Learner | None = None
        self._key: tuple | None = None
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
            key = self._data_key()
            if not force and key == self._key:
                return None
            previous, self._key = self._key, key
            if not session.enabled_demonstrations():
                self._show({}, final=True, message="No model yet: record demonstrations (or enable some).")
                return None
            opened = previous is None or previous[0] != id(session)
            if not force and opened and self._adopt_stored():  # a session just opened
                return None
            settings: dict[str, Any] = {"n_states": None if self.by_bic else int(self.n_states),
                                        "candidates": list(CANDIDATES), "orientation": self.orientation,
                                        "criterion": self.criterion, **self.hmm_options}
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
              orientation: bool | None = None) -> None:
        """Change how K is chosen (or whether the orientation is learned); refits when that
        changes the model."""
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
        """Wait until the shown models are final for the current data (tests, scripts)."""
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
        return (id(session), demos, self.by_bic, None if self.by_bic else self.n_states, self.orientation,
                self.criterion)

    def _adopt_stored(self) -> bool:
        """Show the session's stored models if they were fitted on exactly these demonstrations."""
        session = self.app.session
        names = [d.name for d in session.enabled_demonstrations()]
        frames = session_frames(session)
        if not frames or any(f not in session.models for f in frames):
            return False
        results = {f: FitResult.from_record(f, session.models[f]) for f in frames}
        for r in results.values():
            chosen = r.settings.get("chosen_by")
            if r.settings.get("demonstrations") != names or (chosen not in (None, "fixed")) != self.by_bic \
                    or (self.by_bic and chosen != self.criterion) or (not self.by_bic and r.n_states != self.n_states):
                return False
        # A stored model keeps its own choice of orientation (the checkbox follows it).
        self.orientation = any(bool(r.settings.get("orientation")) for r in results.values())
        self._key = self._data_key()
        self._show(results, final=True, message=self._describe(results))
        return True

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
        if job != self._job:
            return
        provisional = any(r.provisional for r in results.values())
        if not provisional:
            with self._lock:
                store_results(self.app.session, results)
        self._show(results, final=not provisional, message=self._describe(results))

    def _describe(self, results: dict[str, FitResult]) -> str:
        """Markdown for the panel; names, errors and notes (they quote demonstration names and
        files) are shown as text, never as markup."""
        lines = []
        for frame, r in results.items():
            if r.ok:
                chosen = r.settings.get("chosen_by")
                how = f"by {markdown_text(str(chosen))}" if chosen not in (None, "fixed") else "fixed"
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
        """Keep each model's frame node on its landmark (after a landmark was moved)."""
        for frame in self.view.frames:
            self.view.place(frame, self.app.landmark_matrix(frame))
