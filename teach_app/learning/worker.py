"""Background learning: one HMM per landmark frame, fitted in a spawn worker process.

:class:`Learner` runs :func:`teach_app.learning.fitting.fit_frames` (the pure fit: K by BIC or fixed,
progress, cancellation, failures turned into error results) in one ``spawn`` worker process
so that the server's GIL stays free; the worker shares a sweep's candidates K with a helper
process of its own (:class:`_SweepMap`), so that a sweep uses both cores of a 2-core
machine (at a lower priority than the server, so that a drag stays responsive)::

    with Learner(on_progress=show_progress, on_result=draw_models) as learner:
        job = learner.submit(session, {"n_states": None})   # None: K by BIC
        ...
        learner.submit(session)        # newer data: the stale job stops and is never delivered

Frame data go to the worker as plain dicts of arrays; results come back as :class:`FitResult`
(a :class:`teach_app.session.ModelRecord` of plain arrays, or an error).
"""

from __future__ import annotations

import collections
import functools
import logging
import multiprocessing
import multiprocessing.util
import os
import queue as queue_module
import signal
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from teach_app import BLAS_THREAD_VARIABLES, limit_blas_threads
from teach_app._parent_watch import start_learner_worker
from teach_app.learning.landmark_models import check_fusion_name
from teach_app.learning.fitting import HMM_OPTIONS, FitCancelled, FitResult, check_n_states, fit_frames, frame_items
from teach_app.model import CANDIDATES
from teach_app.model.selection import check_criterion
from teach_app.session import Session
from teach_app.learning.training_data import FrameData

__all__ = ["HMM_OPTIONS", "FitCancelled", "FitResult", "Learner", "PROGRESS_INTERVAL", "fit_frames"]

log = logging.getLogger(__name__)

#: The worker sends at most one EM-iteration progress message per this many seconds.
PROGRESS_INTERVAL = 0.02

# -- the worker process ------------------------------------------------------------------------

_worker: dict[str, Any] = {}

#: Processes that fit a sweep's candidates: the worker and this many helpers less one.
SWEEP_PROCESSES = 2
#: The helpers' niceness above the worker's: the server's drag and IK come first (at 5 the
#: drag's round trip during a fit was 1.35-1.85x idle in ``bench server``, at 19 1.04-1.15x).
HELPER_NICENESS = 19
#: A helper's candidate that has run this many times this process's slowest fit of the sweep,
#: and at least STEAL_AFTER_MIN s, is fitted here as well: the helper is starved by other work
#: on the machine. (The floor keeps a candidate of larger K, slower than this process's small
#: ones, from being fitted twice on an idle machine.)
STEAL_AFTER = 3.0
STEAL_AFTER_MIN = 1.0
#: How often the worker, waiting for a helper's result, checks that its job still stands (s).
WAIT_POLL = 0.05


def _init_worker(messages: Any, latest: Any, sweep_processes: int = SWEEP_PROCESSES) -> None:
    """Pool initializer (after :func:`teach_app._parent_watch.start_learner_worker` started
    the watch that ends an orphaned worker): the queue and the latest-job counter arrive by
    inheritance. Starts the sweep's helper process (warming it up in the background)."""
    _worker["messages"], _worker["latest"] = messages, latest
    _worker["map"] = map
    if sweep_processes > 1:
        context = multiprocessing.get_context("spawn")
        # The sweep under way (_Sweep.number): a candidate of a search that has stopped stops too.
        _worker["sweep"] = sweep = context.Value("q", 0)
        helpers = ProcessPoolExecutor(max_workers=sweep_processes - 1, mp_context=context,
                                      initializer=_init_helper, initargs=(os.getpid(), latest, sweep))
        helpers.submit(_worker_pid)  # start it now: spawn and imports take about a second
        # A worker joins its children when it ends, before its executors' exit hooks run, and
        # its queues close at exit priority 10: stop the helpers before both, or the worker
        # (and the learner's shutdown) waits forever.
        multiprocessing.util.Finalize(helpers, _stop_helpers, args=(helpers,), exitpriority=100)
        signal.signal(signal.SIGTERM, _end_on_terminate)
        _worker["map"] = _SweepMap(helpers, sweep_processes - 1, sweep, latest)


def _stop_helpers(helpers: ProcessPoolExecutor) -> None:
    """End the helpers without waiting for what they run: a helper holds nothing worth keeping,
    and one starved below its niceness (a busy machine) can take a minute to finish even its
    imports, which the worker's exit, and so the server's, would wait for."""
    helpers.shutdown(wait=False, cancel_futures=True)
    for process in _terminate_children():
        process.join(1.0)


def _end_on_terminate(signum: int, frame: Any) -> None:
    """A worker terminated by its learner's shutdown (:func:`_end_pool`) takes its helpers with
    it: one still starting would otherwise fail on the worker's vanished semaphores, with a
    traceback on the server's terminal."""
    _terminate_children()
    os._exit(0)


def _terminate_children() -> list[multiprocessing.process.BaseProcess]:
    """Terminate this worker's children (its helpers, its only ones) and return them."""
    children = multiprocessing.active_children()
    for process in children:
        process.terminate()
    return children


def _init_helper(parent: int, latest: Any, sweep: Any) -> None:
    """A sweep helper ends itself with its worker, runs below its priority, sees the latest
    job number (to stop a superseded job's fit), and has the model imported before its first
    candidate."""
    from teach_app._parent_watch import watch_parent

    watch_parent(parent)
    try:
        os.nice(HELPER_NICENESS)
    except OSError:  # not allowed here: same priority then
        pass
    _worker["latest"], _worker["sweep"] = latest, sweep
    import teach_app.model.selection  # noqa: F401


def _helper_step(job: int, sweep: int, iteration: int, log_likelihood: float) -> None:
    """A helper's EM-iteration hook: the fit of a superseded job, or of a search that has
    stopped, stops here."""
    if _worker["latest"].value != job or _worker["sweep"].value != sweep:
        raise FitCancelled


class _SweepMap:
    """A ``map`` for :func:`teach_app.model.select_n_states` that shares a sweep's candidates
    between this process and the helper processes as each becomes free: the next candidate in
    increasing K goes to whichever is free first (a helper is handed its next one the moment
    it returns a result). This process fits its candidates with their progress and cancel
    hooks; a helper's progress is reported when it is done, and it stops at its next EM
    iteration once ``job`` is superseded. Results come lazily in the candidates' order;
    closing it (a search that stopped) drops the candidates nobody has started.

    (A fixed share, every other candidate to the helper, left this process waiting for the
    helper's first result before it began, and one of the two idle for the last ~0.2 s of a
    sweep of 8 demonstrations: 0.71 s against 0.57 s from a demonstration's end to the final
    model, ``teach-app bench learning --only demonstration-end``.)"""

    def __init__(self, helpers: ProcessPoolExecutor, n_helpers: int, counter: Any, latest: Any) -> None:
        self.helpers, self.n_helpers = helpers, n_helpers
        self.counter = counter  # shared with the helpers: the number of the sweep under way
        self.latest = latest    # the newest job's number (a superseded job stops waiting)
        self.job = 0          # the job whose candidates are fitted now (set by _run_job)
        self.broken = False   # a helper died: every candidate is fitted here from then on

    def __call__(self, fn: Callable, items: Any) -> _Sweep:
        with self.counter.get_lock():
            self.counter.value += 1
            number = self.counter.value
        sweep = _Sweep(self, fn, list(items), number)
        for _ in range(self.n_helpers):
            sweep.hand_out()  # at once, not at the first result: the caller may fit a preview meanwhile
        return sweep


class _Sweep:
    """One call of :class:`_SweepMap`: an iterator over ``fn(item)`` in the items' order
    (items ``(prepared, K, ...)`` of :func:`teach_app.model.selection.fit_candidate`)."""

    def __init__(self, owner: _SweepMap, fn: Callable, items: list, number: int) -> None:
        self.owner, self.fn, self.items, self.number = owner, fn, items, number
        self.step = functools.partial(_helper_step, owner.job, number)
        self.horizon = float("inf")  # the largest K the search may still need (hold_beyond)
        self.lock = threading.Lock()
        self.free = collections.deque(range(len(items)))  # not taken by anyone yet, in order
        self.remote: dict[int, Future] = {}
        self.local: dict[int, Any] = {}
        self.next = 0
        self.closed = False
        self.handed: dict[int, float] = {}  # when each item went to a helper (monotonic s)
        self.pace = 0.0  # this process's slowest fit of the sweep so far (s)

    def hand_out(self, _: Future | None = None) -> None:
        """Give a helper the next free item (also as a helper's result arrives, in the executor's thread)."""
        with self.lock:
            if self.closed or self.owner.broken or not self.free:
                return
            i = self.free.popleft()
            try:
                future = self.owner.helpers.submit(self.fn, (*self.items[i][:3], self.step))
            except RuntimeError:  # BrokenProcessPool, or shut down
                self.owner.broken = True
                self.free.appendleft(i)
                return
            self.remote[i] = future
            self.handed[i] = time.monotonic()
        future.add_done_callback(self.hand_out)

    def __iter__(self) -> _Sweep:
        return self

    def __next__(self) -> Any:
        i = self.next
        if i >= len(self.items):
            raise StopIteration
        while i not in self.local:
            with self.lock:
                future = self.remote.get(i)
                # While a helper has i: the next free one, if the search may still need it.
                wanted = self.free and (self.free[0] == i or self.items[self.free[0]][1] <= self.horizon)
                mine = self.free.popleft() if wanted and (future is None or not future.done()) else None
            if mine is not None:  # (i itself, or a later one while a helper has i)
                self._fit_here(mine)
                continue
            try:
                self.local[i] = self._helper_result(i, future)
            except BrokenProcessPool:
                self.owner.broken = True
                self._fit_here(i)
            except TimeoutError:  # the helper is starved (a busy machine): i is fitted here too
                self._fit_here(i)
        self.next += 1
        return self.local.pop(i)

    def _fit_here(self, i: int) -> None:
        started = time.monotonic()
        self.local[i] = self.fn(self.items[i])
        self.pace = max(self.pace, time.monotonic() - started)

    def _helper_result(self, i: int, future: Future) -> Any:
        """The helper's result for ``i``. Raises ``FitCancelled`` once the job is superseded (a
        new submission, or the learner's shutdown), and ``TimeoutError`` when the helper has
        taken more than :data:`STEAL_AFTER` times this process's slowest fit of the sweep and
        at least :data:`STEAL_AFTER_MIN` s."""
        limit = max(STEAL_AFTER * self.pace, STEAL_AFTER_MIN)
        while True:
            try:
                return future.result(WAIT_POLL)
            except TimeoutError:
                if self.owner.latest.value != self.owner.job:
                    raise FitCancelled from None
                if time.monotonic() - self.handed[i] > limit:
                    raise

    def hold_beyond(self, k: float) -> None:
        """The search needs no candidate above ``k`` unless its choice changes: this process
        starts none of those while it waits for a helper (the helpers may)."""
        self.horizon = k

    def close(self) -> None:
        """Drop what nobody has started, and stop what a helper runs (a search that stopped)."""
        with self.lock:
            self.closed = True
        for future in self.remote.values():
            future.cancel()
        with self.owner.counter.get_lock():
            if self.owner.counter.value == self.number:
                self.owner.counter.value += 1


def _worker_pid() -> int:
    return os.getpid()


def _run_job(job: int, frames: list[dict[str, Any]], settings: dict[str, Any]) -> None:
    """Fit, then put ``("result", job, {frame: FitResult})`` on the queue, after the
    job's progress messages (one process, one queue: they arrive in order). A superseded job
    stops at its next EM iteration and puts nothing."""
    messages, latest = _worker["messages"], _worker["latest"]
    sweep = _worker.get("map", map)
    if isinstance(sweep, _SweepMap):
        sweep.job = job
    last = [0.0]

    def progress(info: dict) -> None:
        now = time.monotonic()
        if info.get("iteration") == 1 or "bic" in info or "error" in info or now - last[0] >= PROGRESS_INTERVAL:
            last[0] = now
            messages.put(("progress", job, info))

    items: list[FrameData | FitResult] = [FitResult(f["frame"], error=f["error"]) if "error" in f
                                          else FrameData.from_dict(f) for f in frames]

    def merged(fitted: dict[str, FitResult]) -> dict[str, FitResult]:
        return {i.frame: i if isinstance(i, FitResult) else fitted[i.frame] for i in items}

    try:
        fitted = fit_frames([i for i in items if isinstance(i, FrameData)], progress=progress,
                            cancel=lambda: latest.value != job, map=sweep,
                            on_preview=lambda r: messages.put(("preview", job, merged(r))), **settings)
        results = merged(fitted)
    except FitCancelled:
        return
    except Exception as exc:  # fit_frames turns failures into results; this is the last guard
        message = f"the fit failed: {type(exc).__name__}: {exc}"
        log.debug("job %d failed\n%s", job, traceback.format_exc())
        results = {i.frame: FitResult(i.frame, error=message) for i in items}
    messages.put(("result", job, results))


# -- the parent side ---------------------------------------------------------------------------

ProgressCallback = Callable[[int, dict], None]
ResultCallback = Callable[[int, dict[str, FitResult]], None]

#: Seconds a shut-down worker has to end by itself (its job stops at the next EM iteration and
#: it stops its helpers) before it is terminated: a worker still importing on a busy machine, or
#: in a long reproduction, would hold the server's exit for seconds.
SHUTDOWN_GRACE = 0.5


def _end_pool(executor: ProcessPoolExecutor, grace: float) -> None:
    """Shut ``executor`` down, terminating its processes that have not ended within ``grace``
    s. Nothing of a worker is worth waiting for after a shutdown: its results are dropped, and
    its helpers end themselves with it (:func:`teach_app._parent_watch.watch_parent`)."""
    processes = getattr(executor, "_processes", None)  # pid -> Process, in CPython's pool
    if processes is None:  # not that pool: wait, as the standard library does
        executor.shutdown(wait=True, cancel_futures=True)
        return
    processes = list(processes.values())  # (shutdown forgets them)
    executor.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + grace
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.terminate()  # (the worker ends its helpers: _end_on_terminate)
            process.join(0.5)
        if process.is_alive():  # (a stopped process, or one that ignores the request)
            process.kill()
            process.join(1.0)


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
    starts a fresh worker. ``sweep_processes``: how many processes fit a sweep's candidates
    (the worker and ``sweep_processes - 1`` helpers it starts; 1: the worker alone).
    """

    def __init__(self, *, on_progress: ProgressCallback | None = None,
                 on_result: ResultCallback | None = None, sweep_processes: int = SWEEP_PROCESSES) -> None:
        if sweep_processes < 1:
            raise ValueError(f"sweep_processes must be at least 1, got {sweep_processes}")
        self.sweep_processes = int(sweep_processes)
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
        # The worker ends itself when this process is gone, also after a crash or SIGKILL.
        executor = ProcessPoolExecutor(max_workers=1, mp_context=self._context, initializer=start_learner_worker,
                                       initargs=(os.getpid(), self._messages, self._latest, self.sweep_processes))
        # The worker inherits the environment when it is spawned, which submit does at once:
        # single-threaded BLAS there (teach_app.limit_blas_threads), the server's own unchanged.
        saved = {name: os.environ.get(name) for name in BLAS_THREAD_VARIABLES}
        limit_blas_threads()
        try:
            executor.submit(_worker_pid)  # start and warm up the worker now
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
        return executor

    # -- public API ---------------------------------------------------------------------------

    def submit(self, source: Session | FrameData | Sequence[FrameData],
               settings: Mapping[str, Any] | None = None) -> int:
        """Start fitting ``source`` (a session or frame data); returns the job id.

        ``settings``: ``n_states`` (None: chosen by ``criterion``, see
        :mod:`teach_app.model.selection`), ``candidates``, ``preview_states`` (K chosen: first
        deliver a provisional fit with this K, e.g. the K of the model shown now),
        ``orientation`` (session only) and :data:`HMM_OPTIONS`. A job still running is
        superseded: it stops at its next EM iteration and its result is dropped. A session is
        turned into frame data here, in the caller's thread (3-6 ms for 8 demonstrations of
        2 s); bad settings raise ``ValueError`` here.
        """
        settings = dict(settings or {})
        orientation = bool(settings.pop("orientation", False))
        unknown = set(settings) - {"n_states", "candidates", "preview_states", "criterion", "fusion", *HMM_OPTIONS}
        if unknown:
            raise ValueError(f"unknown learning settings {sorted(unknown)}; use n_states, candidates, "
                             f"preview_states, criterion, fusion, orientation, {', '.join(HMM_OPTIONS)}")
        if "fusion" in settings:
            check_fusion_name(settings["fusion"])
        if "criterion" in settings:
            check_criterion(settings["criterion"])
        for name in ("n_states", "preview_states"):
            if settings.get(name) is not None:
                check_n_states(settings[name])
        settings["candidates"] = [check_n_states(k) for k in settings.get("candidates", CANDIDATES)]
        frames = [{"frame": item.frame, "error": item.error} if isinstance(item, FitResult) else item.to_dict()
                  for item in frame_items(source, orientation)]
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
        """Stop the running job and the worker process (ended after :data:`SHUTDOWN_GRACE` s if it
        has not ended by itself); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._job += 1
            self._latest.value = self._job
        _end_pool(self._executor, SHUTDOWN_GRACE)
        if threading.current_thread() is not self._drainer:  # shut down from a callback
            self._drainer.join(timeout=10)
        self._messages.close()  # (nothing was put here: no feeder thread to join)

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
        self._deliver_result(job, {f["frame"]: FitResult(f["frame"], error=message) for f in frames})

    def _drain(self) -> None:
        while True:
            messages = self._messages
            try:
                kind, job, body = messages.get(timeout=0.2)
            except queue_module.Empty:
                if self._closed:
                    return
                continue
            except Exception:  # a queue left broken by a killed worker is replaced on restart
                if self._closed:
                    return
                time.sleep(0.05)
                continue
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

    def _deliver_result(self, job: int, body: dict[str, FitResult], final: bool = True) -> None:
        with self._lock:
            if job != self._job or job <= self._finished or self._closed:
                return
            if final:
                self._finished = job
            if self.on_result is None:
                return
            try:
                self.on_result(job, dict(body))
            except Exception:
                log.exception("on_result callback failed")
