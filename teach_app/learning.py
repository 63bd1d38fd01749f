"""Background learning: one HMM per landmark frame, fitted in a spawn process pool.

:func:`fit_frames` is the pure fit (K by BIC or fixed, progress, cancellation, failures turned
into error results); :class:`Learner` runs it in one ``spawn`` worker process so that the
server's GIL stays free::

    with Learner(on_progress=show_progress, on_result=draw_models) as learner:
        job = learner.submit(session, {"n_states": None})   # None: K by BIC
        ...
        learner.submit(session)        # newer data: the stale job stops and is never delivered

Only plain arrays, lists and dicts cross between the processes.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import queue as queue_module
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teach_app.model import HMM
from teach_app.session import ModelRecord, Session
from teach_app.training_data import FrameData, frame_data, session_frames

log = logging.getLogger(__name__)

#: Hyper-parameters of :class:`teach_app.model.HMM` that a fit may set.
HMM_OPTIONS = ("max_iter", "tol", "reg", "init", "left_to_right", "random_state")
#: The worker sends at most one EM-iteration progress message per this many seconds.
PROGRESS_INTERVAL = 0.02


class FitCancelled(Exception):
    """Raised out of :func:`fit_frames` when its ``cancel()`` returns True."""


@dataclass
class FitResult:
    """The model learned in one frame, or why there is none.

    Attributes:
        frame: landmark name or "world".
        n_states: the K used (0 when the fit failed).
        priors, trans, means, covs, finals: HMM parameters ``(K,)``, ``(K, K)``, ``(K, D)``,
            ``(K, D, D)``, ``(K,)``; None when the fit failed.
        bic: ``{K: bic}`` for every candidate that could be fitted.
        log_likelihoods: the EM log-likelihood curve of the chosen model, one per iteration.
        settings: JSON-ready dict: dims, dt, effector, orientation reference, HMM options,
            how K was chosen, candidates that failed, notes on left-out demonstrations, seconds.
        error: a message for the user when no model could be fitted, else None.
        provisional: a quick preview (K fixed) delivered while the BIC search goes on.
    """

    frame: str
    n_states: int = 0
    priors: np.ndarray | None = None
    trans: np.ndarray | None = None
    means: np.ndarray | None = None
    covs: np.ndarray | None = None
    finals: np.ndarray | None = None
    bic: dict[int, float] = field(default_factory=dict)
    log_likelihoods: list[float] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    provisional: bool = False

    @property
    def ok(self) -> bool:
        return self.error is None

    def model(self) -> HMM:
        """The fitted :class:`HMM` (raises ``ValueError`` with the error of a failed fit)."""
        if not self.ok:
            raise ValueError(f"frame {self.frame!r} has no model: {self.error}")
        return HMM.from_params(self.priors, self.trans, self.means, self.covs, finals=self.finals)

    def record(self) -> ModelRecord:
        """The :class:`ModelRecord` to store with ``session.set_model(frame, ...)``."""
        self.model()  # the same error for a failed fit
        settings = dict(self.settings, bic={str(k): v for k, v in self.bic.items()},
                        log_likelihoods=list(self.log_likelihoods), finals=np.asarray(self.finals).tolist())
        return ModelRecord(self.priors, self.trans, self.means, self.covs, settings)

    @classmethod
    def from_record(cls, frame: str, record: ModelRecord) -> FitResult:
        """The inverse of :meth:`record` (e.g. for a model loaded with a session)."""
        settings = dict(record.settings)
        bic = {int(k): float(v) for k, v in settings.pop("bic", {}).items()}
        log_likelihoods = [float(v) for v in settings.pop("log_likelihoods", [])]
        finals = settings.pop("finals", None)
        return cls(frame, len(record.priors), np.array(record.priors), np.array(record.trans),
                   np.array(record.means), np.array(record.covs),
                   None if finals is None else np.asarray(finals, dtype=np.float64), bic, log_likelihoods, settings)

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FitResult:
        return cls(**d)


# -- the fit (runs in the worker process) ------------------------------------------------------

def fit_frames(source: Session | FrameData | Sequence[FrameData], *, n_states: int | None = None,
               candidates: Iterable[int] = range(1, 13), progress: Callable[[dict], None] | None = None,
               cancel: Callable[[], bool] | None = None, preview_states: int | None = None,
               on_preview: Callable[[dict[str, FitResult]], None] | None = None, orientation: bool = False,
               **hmm_options: Any) -> dict[str, FitResult]:
    """Fit one HMM per frame; returns ``{frame: FitResult}`` in frame order.

    ``source`` is a session (its frames by :func:`teach_app.training_data.session_frames`, with
    ``orientation`` as in :func:`teach_app.training_data.frame_data`) or prepared frame data.
    ``n_states=None`` picks K by BIC over ``candidates``; an int fixes it. ``hmm_options`` go to
    :class:`HMM` (see :data:`HMM_OPTIONS`).

    Preview: with K by BIC, ``preview_states`` and ``on_preview``, every frame is first fitted
    with ``preview_states`` states and ``on_preview({frame: FitResult})`` gets those results
    (``provisional=True``) before the BIC search (which reuses that fit): a quick model to draw
    while the search runs.

    ``progress(info)`` gets small dicts: ``phase`` ("bic" or "em"), ``frame``, ``K``,
    ``iteration``, ``log_likelihood``, ``fraction`` (0..1 over the whole job); when a K is
    done also ``bic`` (or ``error``). ``cancel()`` is polled at every EM iteration; when it
    returns True, :class:`FitCancelled` is raised. Every other failure of a frame (too little
    data, degenerate data, bad options) becomes a :class:`FitResult` with ``error`` set.
    """
    unknown = set(hmm_options) - set(HMM_OPTIONS)
    if unknown:
        raise TypeError(f"unknown HMM options {sorted(unknown)}; use {', '.join(HMM_OPTIONS)}")
    items = _frame_items(source, orientation)
    try:
        ks = [_check_k(n_states)] if n_states is not None else sorted({_check_k(k) for k in candidates})
        preview = None if n_states is not None or on_preview is None or preview_states is None \
            else _check_k(preview_states)
    except ValueError as exc:
        return {it.frame: FitResult(it.frame, error=str(exc)) for it in items}
    if not ks:
        return {it.frame: FitResult(it.frame, error="no candidate number of states given") for it in items}
    frames = [it for it in items if isinstance(it, FrameData)]
    first = [preview] if preview is not None else []
    rest = [k for k in ks if k != preview]
    job = _Job(n_states is None, hmm_options, progress, cancel)
    for f in frames:
        job.plan(f, first)
    for f in frames:
        job.plan(f, rest)
    if first:
        for f in frames:
            job.fit(f, preview)
        on_preview({f.frame: job.result(f, first, provisional=True) for f in frames})
    for f in frames:
        for k in rest:
            job.fit(f, k)
    return {it.frame: it if isinstance(it, FitResult) else job.result(it, ks) for it in items}


def _frame_items(source: Session | FrameData | Sequence[FrameData], orientation: bool
                 ) -> list[FrameData | FitResult]:
    """The frames' data, or for a frame whose data cannot be made, an error result."""
    if isinstance(source, FrameData):
        return [source]
    if not isinstance(source, Session):
        return list(source)
    items: list[FrameData | FitResult] = []
    for frame in session_frames(source):
        try:
            items.append(frame_data(source, frame, orientation=orientation))
        except ValueError as exc:
            items.append(FitResult(frame, error=str(exc)))
    return items


def _check_k(k: Any) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"the number of states must be a positive integer, not {k!r}")
    return int(k)


class _Job:
    """The (frame, K) fits of one call of :func:`fit_frames`, in order, and their outcomes.

    For the progress fraction each fit weighs K (its EM cost grows with K)."""

    def __init__(self, by_bic: bool, hmm_options: dict[str, Any], progress: Callable[[dict], None] | None,
                 cancel: Callable[[], bool] | None) -> None:
        self.phase = "bic" if by_bic else "em"
        self.hmm_options, self.progress, self.cancel = hmm_options, progress, cancel
        self.max_iter = max(int(hmm_options.get("max_iter", 100)), 1)
        self.start: dict[tuple[str, int], float] = {}  # (frame, K) -> weight of the fits before
        self.total = 0.0
        self.models: dict[tuple[str, int], tuple[HMM, float]] = {}  # (frame, K) -> (model, BIC)
        self.failed: dict[tuple[str, int], str] = {}
        self.seconds: dict[str, float] = {}

    def plan(self, data: FrameData, ks: list[int]) -> None:
        for k in ks:
            self.start[(data.frame, k)] = self.total
            self.total += k

    def _report(self, data: FrameData, k: int, iteration: int, **info: Any) -> None:
        if self.progress is not None:
            done = self.start[(data.frame, k)] + k * min(iteration / self.max_iter, 1.0)
            self.progress(dict(phase=self.phase, frame=data.frame, K=k, iteration=iteration,
                               fraction=min(done / self.total, 1.0), **info))

    def _check_cancel(self) -> None:
        if self.cancel is not None and self.cancel():
            raise FitCancelled

    def fit(self, data: FrameData, k: int) -> None:
        def step(iteration: int, ll: float) -> None:
            self._check_cancel()
            self._report(data, k, iteration, log_likelihood=ll)

        self._check_cancel()
        start = time.perf_counter()
        try:
            model = HMM(k, **self.hmm_options).fit(data.demos, callback=step)
            bic = model.bic(data.demos)
            if not math.isfinite(bic):
                raise ValueError("non-finite BIC")
        except FitCancelled:
            raise
        except Exception as exc:  # this K does not suit the data (or the options): a message
            message = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            self.failed[(data.frame, k)] = message
            self._report(data, k, self.max_iter, error=message)
        else:
            self.models[(data.frame, k)] = (model, float(bic))
            self._report(data, k, self.max_iter, bic=float(bic), n_iter=model.n_iter_)
        self.seconds[data.frame] = self.seconds.get(data.frame, 0.0) + time.perf_counter() - start

    def result(self, data: FrameData, ks: list[int], provisional: bool = False) -> FitResult:
        """The best of the fits with ``ks`` states (lowest BIC)."""
        fits = {k: self.models[(data.frame, k)] for k in ks if (data.frame, k) in self.models}
        failed = {str(k): self.failed[(data.frame, k)] for k in ks if (data.frame, k) in self.failed}
        bic = {k: b for k, (_, b) in fits.items()}
        settings = {
            "frame": data.frame, "effector": data.effector, "pos_dims": list(data.pos_dims),
            "vel_dims": list(data.vel_dims), "dt": float(data.dt), "orientation": data.orientation,
            "reference": None if data.reference is None else np.asarray(data.reference, dtype=float).tolist(),
            "chosen_by": "bic" if self.phase == "bic" and not provisional else "fixed",
            "candidates": list(ks), "failed": failed, "hmm": dict(self.hmm_options),
            "demonstrations": list(data.names), "notes": list(data.notes), "n_samples": data.n_samples,
            "seconds": self.seconds.get(data.frame, 0.0),
        }
        if not fits:
            reasons = "; ".join(f"K={k}: {msg}" for k, msg in failed.items())
            return FitResult(data.frame, bic=bic, settings=settings, provisional=provisional,
                             error=f"no model could be fitted in frame {data.frame!r} ({reasons})")
        best = fits[min(bic, key=bic.get)][0]
        settings.update(n_states=best.n_states, n_iter=best.n_iter_, converged=bool(best.converged_))
        return FitResult(data.frame, best.n_states, best.priors, best.trans, best.means, best.covs,
                         best.finals, bic, list(best.log_likelihoods_), settings, provisional=provisional)


# -- the worker process ------------------------------------------------------------------------

_worker: dict[str, Any] = {}


def _init_worker(messages: Any, latest: Any) -> None:
    """Pool initializer: the queue and the latest-job counter arrive by inheritance."""
    _worker["messages"], _worker["latest"] = messages, latest


def _worker_pid() -> int:
    return os.getpid()


def _run_job(job: int, frames: list[dict[str, Any]], settings: dict[str, Any]) -> None:
    """Fit, then put ``("result", job, {frame: FitResult dict})`` on the queue, after the
    job's progress messages (one process, one queue: they arrive in order). A superseded job
    stops at its next EM iteration and puts nothing."""
    messages, latest = _worker["messages"], _worker["latest"]
    last = [0.0]

    def progress(info: dict) -> None:
        now = time.monotonic()
        if info.get("iteration") == 1 or "bic" in info or "error" in info or now - last[0] >= PROGRESS_INTERVAL:
            last[0] = now
            messages.put(("progress", job, info))

    items: list[FrameData | FitResult] = [FitResult.from_dict(f) if "error" in f else FrameData.from_dict(f)
                                          for f in frames]

    def merged(fitted: dict[str, FitResult]) -> dict[str, dict]:
        return {i.frame: (i if isinstance(i, FitResult) else fitted[i.frame]).to_dict() for i in items}

    try:
        fitted = fit_frames([i for i in items if isinstance(i, FrameData)], progress=progress,
                            cancel=lambda: latest.value != job,
                            on_preview=lambda r: messages.put(("preview", job, merged(r))), **settings)
        results = merged(fitted)
    except FitCancelled:
        return
    except Exception as exc:  # fit_frames turns failures into results; this is the last guard
        message = f"the fit failed: {type(exc).__name__}: {exc}"
        log.debug("job %d failed\n%s", job, traceback.format_exc())
        results = {i.frame: FitResult(i.frame, error=message).to_dict() for i in items}
    messages.put(("result", job, results))


# -- the parent side ---------------------------------------------------------------------------

ProgressCallback = Callable[[int, dict], None]
ResultCallback = Callable[[int, dict[str, FitResult]], None]


class Learner:
    """Fits models in one background ``spawn`` process; the newest submission wins.

    ``on_progress(job, info)`` gets the progress dicts of :func:`fit_frames` (throttled to
    one EM-iteration message per :data:`PROGRESS_INTERVAL`); ``on_result(job, {frame:
    FitResult})`` gets the results, once per job (and before that once more with
    ``provisional`` results when the job asked for a ``preview_states`` preview). Both run in
    the learner's threads, one at a time, never for a superseded job: once :meth:`submit` has
    returned, nothing of an older job is delivered. Keep them short (hand drawing to your own
    thread).

    The worker process is started at construction and warmed up (it imports numpy, scipy and
    the model), so spawn's ~1 s is paid when the server starts, not at the first fit. A worker
    that dies (killed, out of memory) gives its job an error result; the next submission
    starts a fresh worker.
    """

    def __init__(self, *, on_progress: ProgressCallback | None = None,
                 on_result: ResultCallback | None = None) -> None:
        self.on_progress = on_progress
        self.on_result = on_result
        self._context = multiprocessing.get_context("spawn")
        self._lock = threading.RLock()  # guards job numbers and serialises delivery
        self._job = 0                   # the newest job submitted
        self._finished = 0              # the newest job delivered
        self._closed = False
        self._latest = self._context.Value("q", 0)
        self._messages = self._context.Queue()
        self._executor = self._new_executor()
        self._broken = False
        self._drainer = threading.Thread(target=self._drain, name="learner-drainer", daemon=True)
        self._drainer.start()

    def _new_executor(self) -> ProcessPoolExecutor:
        executor = ProcessPoolExecutor(max_workers=1, mp_context=self._context, initializer=_init_worker,
                                       initargs=(self._messages, self._latest))
        executor.submit(_worker_pid)  # start and warm up the worker now
        return executor

    # -- public API ---------------------------------------------------------------------------

    def submit(self, source: Session | FrameData | Sequence[FrameData],
               settings: Mapping[str, Any] | None = None) -> int:
        """Start fitting ``source`` (a session or frame data); returns the job id.

        ``settings``: ``n_states`` (None: by BIC), ``candidates``, ``preview_states`` (with
        BIC: first deliver a provisional fit with this K, e.g. the K of the model shown now),
        ``orientation`` (session only) and :data:`HMM_OPTIONS`. A job still running is
        superseded: it stops at its next EM iteration and its result is dropped. A session is
        turned into frame data here, in the caller's thread (3-6 ms for 8 demonstrations of
        2 s); bad settings raise ``ValueError`` here.
        """
        settings = dict(settings or {})
        orientation = bool(settings.pop("orientation", False))
        unknown = set(settings) - {"n_states", "candidates", "preview_states", *HMM_OPTIONS}
        if unknown:
            raise ValueError(f"unknown learning settings {sorted(unknown)}; use n_states, candidates, "
                             f"preview_states, orientation, {', '.join(HMM_OPTIONS)}")
        for name in ("n_states", "preview_states"):
            if settings.get(name) is not None:
                _check_k(settings[name])
        settings["candidates"] = [_check_k(k) for k in settings.get("candidates", range(1, 13))]
        frames = [item.to_dict() for item in _frame_items(source, orientation)]
        with self._lock:
            if self._closed:
                raise RuntimeError("the learner is shut down: create a new Learner")
            if self._broken:
                self._restart()
            self._job += 1
            job = self._job
            self._latest.value = job
            try:
                future = self._executor.submit(_run_job, job, frames, settings)
            except RuntimeError:  # the pool broke between two jobs
                self._restart()
                future = self._executor.submit(_run_job, job, frames, settings)
        future.add_done_callback(lambda f, job=job: self._job_done(job, f, frames))
        return job

    def cancel(self) -> None:
        """Stop the running job; its result is never delivered."""
        with self._lock:
            self._job += 1
            self._latest.value = self._finished = self._job

    @property
    def busy(self) -> bool:
        """True while the newest job has not been delivered."""
        with self._lock:
            return self._finished < self._job and self._job > 0 and not self._closed

    def ping(self, timeout: float = 30.0) -> int:
        """The worker's process id, once it answers (waits for a running job to finish).
        Raises ``BrokenProcessPool`` when the worker could not start (spawn needs the main
        module to be a file with an ``if __name__ == "__main__":`` guard)."""
        with self._lock:
            executor = self._executor
        return executor.submit(_worker_pid).result(timeout)

    def shutdown(self) -> None:
        """Stop the running job and the worker process; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._job += 1
            self._latest.value = self._job
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._messages.put(("stop", 0, None))
        if threading.current_thread() is not self._drainer:  # shut down from a callback
            self._drainer.join(timeout=10)
        self._messages.close()
        self._messages.join_thread()

    def __enter__(self) -> Learner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # -- internals ----------------------------------------------------------------------------

    def _restart(self) -> None:
        """A fresh worker (and queue: a killed worker may hold the old queue's lock)."""
        old = self._executor
        old.shutdown(wait=False, cancel_futures=True)
        self._messages = self._context.Queue()
        self._executor = self._new_executor()
        self._broken = False

    def _job_done(self, job: int, future: Future, frames: list[dict[str, Any]]) -> None:
        exc = future.exception() if not future.cancelled() else None
        if exc is None:
            return  # the result came through the queue
        with self._lock:
            self._broken = True
        message = f"the learning process stopped ({type(exc).__name__}: {exc}); fit again"
        self._deliver_result(job, {f["frame"]: FitResult(f["frame"], error=message).to_dict() for f in frames})

    def _drain(self) -> None:
        while True:
            messages = self._messages
            try:
                kind, job, body = messages.get(timeout=0.2)
            except queue_module.Empty:
                continue
            except Exception:  # a queue left broken by a killed worker is replaced on restart
                if self._closed:
                    return
                time.sleep(0.05)
                continue
            if kind == "stop":
                return
            try:
                if kind in ("result", "preview"):
                    self._deliver_result(job, body, final=kind == "result")
                elif kind == "progress":
                    self._deliver_progress(job, body)
            except Exception:  # the drainer must outlive any bad message
                log.exception("learner could not deliver a %s message", kind)

    def _deliver_progress(self, job: int, info: dict) -> None:
        with self._lock:
            if job != self._job or job <= self._finished or self._closed or self.on_progress is None:
                return
            try:
                self.on_progress(job, info)
            except Exception:
                log.exception("on_progress callback failed")

    def _deliver_result(self, job: int, body: dict[str, dict], final: bool = True) -> None:
        with self._lock:
            if job != self._job or job <= self._finished or self._closed:
                return
            if final:
                self._finished = job
            if self.on_result is None:
                return
            try:
                self.on_result(job, {f: FitResult.from_dict(r) for f, r in body.items()})
            except Exception:
                log.exception("on_result callback failed")
