"""``teach-app bench model``: Baum-Welch against hmmlearn, BIC sweep, reproduction step against gmr.

Data: 8 demonstrations x 200 samples, D = 12, K = 8 (random-walk motions with smooth noise).
Both libraries start from the same parameters with zero regularisation and run the same
number of iterations; the results are compared as well as the times. Times are CPU time of
this process (single-threaded BLAS), best of several runs, ours and the reference's taken in
turns (on a shared machine whose speed drifts, runs taken one after the other moved the
ratios by up to 20%).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from functools import partial

from teach_app.bench import report, timeit_in_turns
from teach_app.bench import timeit as _timeit
from teach_app.model import CANDIDATES, HMM, Reproducer, select_n_states


# CPU time of this process: BLAS is single-threaded, and the machine may be shared.
timeit = partial(_timeit, clock=time.process_time)


def demonstrations(n_demos: int = 8, n: int = 200, d: int = 12, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.normal(size=(n, d)), 0) * 0.05 for _ in range(n_demos)]


def _hmmlearn(model: HMM, n_iter: int, implementation: str = "scaling"):
    from hmmlearn.hmm import GaussianHMM

    ref = GaussianHMM(model.n_states, covariance_type="full", n_iter=n_iter, tol=-np.inf, init_params="",
                      params="stmc", covars_prior=0, covars_weight=0, means_weight=0, startprob_prior=1,
                      transmat_prior=1, implementation=implementation)
    ref.startprob_, ref.transmat_ = model.priors.copy(), model.trans.copy()
    ref.means_, ref.covars_ = model.means.copy(), model.covs.copy()
    return ref


def bench_baum_welch(demos: list[np.ndarray], k: int, n_iter: int, rounds: int = 7) -> dict:
    """Per-iteration time of whole fits (``n_iter`` iterations from the same start), ours and
    hmmlearn's taken in turns, best of ``rounds`` each: on a machine whose speed drifts (a
    shared VM), both see the same conditions. The reference is hmmlearn's faster "scaling"
    implementation; its default ("log") is reported too."""
    start = HMM(k, max_iter=3).fit(demos)
    params = (start.priors, start.trans, start.means, start.covs)

    def ours() -> HMM:
        return HMM.from_params(*params, reg=0.0, init="params", max_iter=n_iter, tol=-np.inf).fit(demos)

    row = {"measure": f"Baum-Welch iteration (K={k}, D={demos[0].shape[1]}, N={sum(map(len, demos))})"}
    try:
        import hmmlearn  # noqa: F401
    except ImportError:
        row["ours ms"] = timeit(ours, repeat=rounds) / n_iter * 1e3
        row["reference ms"] = "hmmlearn not installed"
        return row
    x, lengths = np.concatenate(demos), [len(d) for d in demos]
    best = timeit_in_turns({"ours": ours, "scaling": lambda: _hmmlearn(start, n_iter).fit(x, lengths),
                            "log": lambda: _hmmlearn(start, n_iter, "log").fit(x, lengths)},
                           rounds=rounds, clock=time.process_time)
    ms = {name: t / n_iter * 1e3 for name, t in best.items()}
    ref, mine = _hmmlearn(start, n_iter).fit(x, lengths), ours()
    row.update({"ours ms": ms["ours"], "reference ms": ms["scaling"], "speed-up": ms["scaling"] / ms["ours"],
                "hmmlearn default (log) ms": ms["log"], "speed-up vs default": ms["log"] / ms["ours"],
                "max rel. diff means": float(np.abs(mine.means - ref.means_).max() / np.abs(ref.means_).max()),
                "max rel. diff covs": float(np.abs(mine.covs - ref.covars_).max() / np.abs(ref.covars_).max())})
    return row


def bench_fit_and_sweep(demos: list[np.ndarray]) -> list[dict]:
    fit = HMM(8)
    t_fit = timeit(lambda: fit.fit(demos), repeat=3, warmup=0)
    t0 = time.process_time()
    best, _ = select_n_states(demos, CANDIDATES)
    t_sweep = time.process_time() - t0
    rows = [{"measure": "whole fit K=8 to convergence", "ours ms": t_fit * 1e3, "iterations": fit.n_iter_,
             "target ms": 500.0},
            {"measure": "BIC sweep K=1..12, sequential (CPU)", "ours ms": t_sweep * 1e3, "best K": best.n_states,
             "target ms": 500.0}]
    # Both cores: a spawn pool of two processes (started beforehand, as the app's worker is),
    # largest K first so that the two queues finish together. Wall time.
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from teach_app.model.selection import fit_candidate, prepare

    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        # Warm both workers (imports, first calls) as the app's long-lived worker already is.
        list(pool.map(fit_candidate, [(prepare(demos[:2], "bic"), 2, {"max_iter": 2})] * 4))
        t0 = time.perf_counter()
        best2, _ = select_n_states(demos, range(12, 0, -1), map=pool.map)
        t_parallel = time.perf_counter() - t0
    rows.append({"measure": "BIC sweep K=1..12, 2 processes (wall)", "ours ms": t_parallel * 1e3,
                 "best K": best2.n_states, "target ms": 500.0})
    return rows


def bench_reproduction(demos: list[np.ndarray]) -> list[dict]:
    p = demos[0].shape[1] // 2
    model = HMM(8).fit([np.hstack([d[:, :p], np.gradient(d[:, :p], 0.01, axis=0)]) for d in demos])
    rep = Reproducer(model, pos_dims=range(p), vel_dims=range(p, 2 * p), dt=0.01)
    x0 = model.means[0, :p]
    # The single step also through the batched code path (a batch of one), which the paper's
    # form, the basic controller and fused landmark frames use.
    runs = {"single": lambda: rep.rollout(x0, 1000), "general": lambda: rep.rollout(x0[None], 1000),
            "batch": lambda: rep.rollout(np.tile(x0, (16, 1)), 1000)}
    try:
        from gmr import GMM

        ref = GMM(8, priors=model.priors, means=model.means, covariances=model.covs)
        runs["gmr"] = lambda: ref.predict(np.arange(p), x0[None])
    except ImportError:
        pass
    best = timeit_in_turns(runs, rounds=5, number={"gmr": 20}, clock=time.process_time)
    single, general, batch = best["single"] / 1000, best["general"] / 1000, best["batch"]
    rows = [{"measure": f"reproduction step, 1 start (K=8, P={p})", "ours ms": single * 1e3, "target speed-up": 100},
            {"measure": "reproduction step, 1 start, batched code path", "ours ms": general * 1e3},
            {"measure": "reproduction, 16 starts x 1000 steps", "ours ms": batch * 1e3, "target ms": 50.0,
             "per start-step us": batch / 16000 * 1e6}]
    if "gmr" in best:
        query = best["gmr"]
        rows[0].update({"reference ms": query * 1e3, "speed-up": query / single})
        rows[1].update({"reference ms": query * 1e3, "speed-up": query / general})
        rows[2].update({"reference ms": query * 16000 * 1e3, "speed-up": query * 16000 / batch})
    else:
        rows[0]["reference ms"] = "gmr not installed"
    return rows


def bench_scaling() -> list[dict]:
    rows = []
    for n in (1_000, 10_000, 100_000):
        demos = demonstrations(8, n // 8, 12, seed=1)
        model = HMM(8, reg=1e-3, max_iter=5, tol=-np.inf, init="kbins")
        rows.append({"measure": f"fit 5 iterations, N={n}, K=8", "ours ms": timeit(lambda: model.fit(demos), repeat=2, warmup=0) * 1e3})
    demos = demonstrations(8, 200, 12, seed=2)
    for k in (2, 4, 8, 16):
        model = HMM(k, max_iter=5, tol=-np.inf)
        rows.append({"measure": f"fit 5 iterations, N=1600, K={k}", "ours ms": timeit(lambda: model.fit(demos), repeat=2, warmup=0) * 1e3})
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench model", description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20, help="Baum-Welch iterations timed (default 20)")
    parser.add_argument("--no-scaling", action="store_true", help="skip the scaling rows (1k..100k samples)")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    demos = demonstrations()
    rows = [bench_baum_welch(demos, 8, args.iterations), *bench_fit_and_sweep(demos), *bench_reproduction(demos)]
    if not args.no_scaling:
        rows += bench_scaling()
    report("teach-app bench model", rows, json_path=args.json)
    return 0
