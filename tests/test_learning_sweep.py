"""The learner's search map: the worker and a helper process share a search's candidates
(teach_app.learning.worker._SweepMap), in a real spawn helper; a helper that gets no CPU holds
up no search."""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor

import pytest

from teach_app.learning.fitting import FitCancelled
from teach_app.learning.worker import STEAL_AFTER_MIN, _init_helper, _SweepMap


def _where(args: tuple) -> tuple[int, int]:
    """A candidate's stand-in work (the map's contract, not a fit): which process did K."""
    _, k, _, *step = args
    for i in range(3):
        if step:
            step[0](i + 1, 0.0)
        time.sleep(0.02)
    return k, os.getpid()


def _spin(args: tuple) -> int:
    """Iterates (calling the EM-iteration hook, as a fit does) for up to 20 s."""
    _, k, _, *step = args
    for i in range(2000):
        if step:
            step[0](i + 1, 0.0)
        time.sleep(0.01)
    return k


def _continue(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:
        pass


@pytest.fixture(scope="module")
def helper():
    context = multiprocessing.get_context("spawn")
    latest, counter = context.Value("q", 0), context.Value("q", 0)
    pool = ProcessPoolExecutor(max_workers=1, mp_context=context, initializer=_init_helper,
                               initargs=(os.getpid(), latest, counter))
    pool.submit(os.getpid).result(timeout=60)
    yield pool, counter, latest
    pool.shutdown(wait=True, cancel_futures=True)


def test_both_processes_take_candidates_and_results_come_in_order(helper):
    pool, counter, latest = helper
    sweep = _SweepMap(pool, 1, counter, latest)
    out = list(sweep(_where, [(None, k, {}) for k in range(1, 9)]))
    assert [k for k, _ in out] == list(range(1, 9))
    pids = {pid for _, pid in out}
    assert os.getpid() in pids and len(pids) == 2  # both took some


def test_the_worker_starts_nothing_beyond_what_the_search_may_need(helper):
    pool, counter, latest = helper
    sweep = _SweepMap(pool, 1, counter, latest)(_where, [(None, k, {}) for k in range(1, 9)])
    sweep.hold_beyond(2)
    first = [next(sweep) for _ in range(2)]
    sweep.close()
    # The helper was handed K = 1 at once; this process fitted K = 2 while it waited for it, and
    # then waited instead of starting K = 3 (above the horizon; the helper may take it).
    assert [k for k, _ in first] == [1, 2]
    assert first[0][1] != os.getpid() and first[1][1] == os.getpid()
    assert sweep.local == {}


def test_a_stopped_search_stops_the_helpers_fit(helper):
    pool, counter, latest = helper
    sweep = _SweepMap(pool, 1, counter, latest)(_spin, [(None, k, {}) for k in (1, 2)])
    time.sleep(1.0)
    running = sweep.remote[0]
    assert running.running()
    started = time.monotonic()
    sweep.close()  # the search stopped: the helper's K = 1 must stop at its next iteration
    with pytest.raises(FitCancelled):
        running.result(timeout=10)
    assert time.monotonic() - started < 5.0
    assert pool.submit(os.getpid).result(timeout=5)  # and the helper is free again


def test_a_starved_helpers_candidate_is_fitted_here(helper):
    pool, counter, latest = helper
    pid = pool.submit(os.getpid).result(timeout=10)
    os.kill(pid, signal.SIGSTOP)  # a helper that gets no CPU (a busy machine, below its niceness)
    threading.Timer(5.0, _continue, (pid,)).start()  # (a waiting map fails, not hangs)
    try:
        started = time.monotonic()
        out = list(_SweepMap(pool, 1, counter, latest)(_where, [(None, k, {}) for k in range(1, 5)]))
        took = time.monotonic() - started
    finally:
        os.kill(pid, signal.SIGCONT)
    # K = 1 went to the helper at once; after STEAL_AFTER_MIN it was fitted here.
    assert out == [(k, os.getpid()) for k in range(1, 5)]
    assert took < 5.0


def test_a_superseded_job_stops_waiting_for_its_helper(helper):
    pool, counter, latest = helper
    pid = pool.submit(os.getpid).result(timeout=10)
    sweep_map = _SweepMap(pool, 1, counter, latest)
    sweep_map.job = latest.value
    os.kill(pid, signal.SIGSTOP)
    try:
        sweep = sweep_map(_where, [(None, 1, {})])  # the helper has the only candidate
        threading.Timer(0.3, lambda: setattr(latest, "value", latest.value + 1)).start()  # a newer job
        started = time.monotonic()
        with pytest.raises(FitCancelled):
            next(sweep)
        assert time.monotonic() - started < STEAL_AFTER_MIN  # it stopped, it did not steal
    finally:
        sweep.close()
        latest.value = sweep_map.job
        os.kill(pid, signal.SIGCONT)
