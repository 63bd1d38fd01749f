"""Choice of the number of states by the Bayesian Information Criterion."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np

from teach_app.model.hmm import HMM


def select_n_states(demos: Sequence[np.ndarray], candidates: Iterable[int] = range(1, 13), *,
                    callback: Callable[[int, float], None] | None = None, **hmm_kwargs) -> tuple[HMM, dict[int, float]]:
    """Fit one HMM per candidate K and keep the one with the lowest BIC.

    Returns the best model and ``{K: bic}`` for every candidate that could be fitted (the UI
    draws this curve). A K that the data cannot support (more states than distinct samples,
    a degenerate covariance) is left out; ``callback(K, bic)`` reports each finished fit.
    """
    scores: dict[int, float] = {}
    best: HMM | None = None
    errors: list[str] = []
    for k in candidates:
        try:
            model = HMM(int(k), **hmm_kwargs).fit(demos)
            bic = model.bic(demos)
        except ValueError as exc:
            errors.append(f"K={k}: {exc}")
            continue
        if not np.isfinite(bic):
            errors.append(f"K={k}: non-finite BIC")
            continue
        scores[int(k)] = float(bic)
        if callback is not None:
            callback(int(k), float(bic))
        if best is None or bic < scores[best.n_states]:
            best = model
    if best is None:
        raise ValueError("no candidate number of states could be fitted: " + "; ".join(errors))
    return best, scores
