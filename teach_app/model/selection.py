"""Choice of the number of states by the Bayesian Information Criterion."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from teach_app.model._demos import check_demos
from teach_app.model.hmm import HMM


def fit_candidate(args: tuple[Sequence[np.ndarray], int, dict[str, Any]]) -> tuple[int, HMM | str, float]:
    """Fit one candidate: ``(demos, K, hmm_kwargs) -> (K, model or error message, bic)``.

    A module-level function so that a process pool's ``map`` can run candidates in parallel.
    """
    demos, k, kwargs = args
    try:
        model = HMM(k, **kwargs).fit(demos)
        bic = model.bic(demos)
    except ValueError as exc:
        return k, str(exc), float("nan")
    if not np.isfinite(bic):
        return k, "non-finite BIC", float("nan")
    return k, model, float(bic)


def select_n_states(demos: Sequence[np.ndarray], candidates: Iterable[int] = range(1, 13), *,
                    callback: Callable[[int, float], None] | None = None,
                    map: Callable[..., Iterator] = map, **hmm_kwargs) -> tuple[HMM, dict[int, float]]:
    """Fit one HMM per candidate K and keep the one with the lowest BIC.

    ``demos``: ``(T_m, D)`` arrays, or one ``(T, D)`` array (checked once, before any fit).

    Returns the best model and ``{K: bic}`` for every candidate that could be fitted (the UI
    draws this curve). A K that the data cannot support (more states than distinct samples,
    a degenerate covariance) is left out; ``callback(K, bic)`` reports each finished fit.
    ``map`` runs the candidates (e.g. ``executor.map`` of a process pool to use every core;
    the builtin runs them in turn).
    """
    demos = check_demos(demos)
    ks = [int(k) for k in candidates]
    if not ks:
        raise ValueError("no candidate numbers of states given: pass e.g. candidates=range(1, 13)")
    scores: dict[int, float] = {}
    best: HMM | None = None
    errors: list[str] = []
    for k, model, bic in map(fit_candidate, [(demos, k, hmm_kwargs) for k in ks]):
        if isinstance(model, str):
            errors.append(f"K={k}: {model}")
            continue
        scores[k] = bic
        if callback is not None:
            callback(k, bic)
        if best is None or bic < scores[best.n_states]:
            best = model
    if best is None:
        raise ValueError("no candidate number of states could be fitted: " + "; ".join(errors))
    return best, scores
