"""Choice of the number of states by the Bayesian Information Criterion."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from teach_app.model._demos import check_demos
from teach_app.model.hmm import HMM


#: The numbers of states K tried by default.
CANDIDATES: tuple[int, ...] = tuple(range(1, 13))

#: What a candidate's fit gives: the model, or why there is none (a message), and its score.
Outcome = tuple[HMM | str, float]


def fit_candidate(args: tuple) -> tuple[int, HMM | str, float]:
    """Fit one candidate: ``(demos, K, hmm_kwargs[, step]) -> (K, model or error message, bic)``.

    ``step(iteration, log_likelihood)``, when given, is called after every EM iteration (it
    may raise to stop the fit). A module-level function so that a process pool's ``map`` can
    run candidates in parallel.
    """
    demos, k, kwargs, *step = args
    try:
        model = HMM(k, **kwargs).fit(demos, callback=step[0] if step else None)
        bic = model.bic(demos)
    except ValueError as exc:
        return k, str(exc), float("nan")
    if not np.isfinite(bic):
        return k, "non-finite BIC", float("nan")
    return k, model, float(bic)


def select_n_states(demos: Sequence[np.ndarray], candidates: Iterable[int] = CANDIDATES, *,
                    on_iteration: Callable[[int, int, float], None] | None = None,
                    on_fit: Callable[[int, HMM | str, float], None] | None = None,
                    cancel: Callable[[], None] | None = None, fitted: Mapping[int, Outcome] | None = None,
                    map: Callable[..., Iterator] = map, **hmm_kwargs) -> tuple[HMM, dict[int, float]]:
    """Fit one HMM per candidate K and keep the one with the lowest BIC.

    ``demos``: ``(T_m, D)`` arrays, or one ``(T, D)`` array (checked once, before any fit).

    Returns the best model and ``{K: bic}`` for every candidate that could be fitted, in the
    order of ``candidates`` (the UI draws this curve). A K that the data cannot support (more
    states than distinct samples, a degenerate covariance) is left out.

    Hooks (the app's progress bar and its cancel button): ``on_iteration(K, iteration,
    log_likelihood)`` after every EM iteration; ``on_fit(K, model or error message, bic)``
    when a candidate is done; ``cancel()`` before every fit and every iteration, which stops
    the search by raising. ``fitted`` holds candidates fitted before, ``{K: (model or error
    message, bic)}``: they are not fitted again (nor reported). ``map`` runs the candidates
    (e.g. ``executor.map`` of a process pool to use every core, then without ``on_iteration``
    and ``cancel``; the builtin runs them in turn).
    """
    demos = check_demos(demos)
    ks = [int(k) for k in candidates]
    if not ks:
        raise ValueError("no candidate numbers of states given: pass e.g. candidates=teach_app.model.CANDIDATES (1 to 12)")
    fitted = dict(fitted or {})
    scores: dict[int, float] = {}
    best: HMM | None = None
    errors: list[str] = []
    fresh = map(fit_candidate, _jobs(demos, [k for k in ks if k not in fitted], hmm_kwargs, on_iteration, cancel))
    for k in ks:
        if k in fitted:
            model, bic = fitted[k]
        else:
            _, model, bic = next(fresh)
            if on_fit is not None:
                on_fit(k, model, bic)
        if isinstance(model, str):
            errors.append(f"K={k}: {model}")
            continue
        scores[k] = bic
        if best is None or bic < scores[best.n_states]:
            best = model
    if best is None:
        raise ValueError("no candidate number of states could be fitted: " + "; ".join(errors))
    return best, scores


def _jobs(demos: list[np.ndarray], ks: list[int], hmm_kwargs: dict[str, Any],
          on_iteration: Callable[[int, int, float], None] | None, cancel: Callable[[], None] | None) -> Iterator[tuple]:
    """The arguments of :func:`fit_candidate`, one K at a time (``cancel()`` before each)."""
    for k in ks:
        if cancel is not None:
            cancel()
        hooked = on_iteration is not None or cancel is not None
        yield (demos, k, hmm_kwargs, functools.partial(_step, k, on_iteration, cancel)) if hooked else (demos, k, hmm_kwargs)


def _step(k: int, on_iteration: Callable[[int, int, float], None] | None, cancel: Callable[[], None] | None,
          iteration: int, log_likelihood: float) -> None:
    if cancel is not None:
        cancel()
    if on_iteration is not None:
        on_iteration(k, iteration, log_likelihood)
