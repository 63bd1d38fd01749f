"""Choice of the number of states K: the paper's BIC, and criteria that suit 100 Hz demonstrations.

The paper picks K by the Bayesian Information Criterion over all samples,
``BIC = -2 log L + n_params log N``. At 100 Hz neighbouring samples of a smooth motion say
almost the same thing, so ``log L`` and ``N`` count far more evidence than the data hold, and
BIC keeps adding states until the top of the range. The criteria here (``criterion=``):

- ``"bic"``: the paper's, over the raw samples;
- ``"bic-effective"``: BIC with the effective number of samples ``N_eff = N / tau``, ``tau``
  the demonstrations' correlation time in samples (:func:`correlation_time`): the
  log-likelihood weighs ``N_eff / N`` and the penalty is ``n_params log N_eff``;
- ``"bic-resampled"``: BIC of models fitted to the demonstrations resampled every ``tau``
  samples (nearly independent samples; a tenth of the cost);
- ``"heldout"``: the held-out demonstrations' log-likelihood (``-2 log L`` of each fold's
  held-out demonstrations under the model fitted to the others, summed; folds stratified
  by motion alternative; at :data:`HELDOUT_STEP`);
- ``"heldout-reproduction"``: the held-out demonstrations' reproduction error
  (:func:`~teach_app.model._criteria.reproduction_errors` of each fold's model from its
  held-out demonstrations' starts);
- ``"reproduction"``: the smallest K whose model reproduces the demonstrations: from every
  demonstration's start a reproduction until rest, scored by
  :func:`~teach_app.model._criteria.reproduction_errors`
  (its path's distance to the demonstration, its end's distance to where the demonstration
  ended, in units of the demonstrations' extent, and whether it came to rest). A candidate
  whose model leaves a reproduction short of rest is fitted again with :data:`STALL_REG`
  (broader states, whose velocity fields have fewer false resting points on the way) and
  the refit kept if more of its reproductions come to rest. The search goes up from K = 1
  and stops at the first K that reproduces every demonstration within :data:`PASS`; if none
  does, K is, among those whose reproductions came to rest most often, the smallest within
  :data:`REL_TOL` (plus :data:`ABS_TOL`) of the best, and the search stops once
  :data:`SETTLED` more states did not change that choice (:func:`enough`).

Every fit here uses the regularisation :data:`REG` unless ``reg`` is given. Every score is
"lower is better"; the chosen model is always fitted to all demonstrations.
:data:`DEFAULT_CRITERION` was chosen by measurement (README, "Choice of K").
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teach_app.model._criteria import (MAX_SELECTION_DEMOS, NOT_AT_REST, correlation_time, folds,
                                       neighbour_errors, per_group, reproduction_errors)
from teach_app.model._demos import check_demos
from teach_app.model.hmm import HMM

#: The numbers of states K tried by default.
CANDIDATES: tuple[int, ...] = tuple(range(1, 13))

#: What a candidate's fit gives: the model, or why there is none (a message), and its BIC
#: (None: not computed; "bic" computes it when it scores that model).
Outcome = tuple[HMM | str, float | None]

CRITERIA = ("bic", "bic-effective", "bic-resampled", "heldout", "heldout-reproduction", "reproduction")
#: The default criterion (docs/method.md section 2, "Choice of K"; docs/benchmarks.md).
DEFAULT_CRITERION = "reproduction"
#: Held-out criteria fit and score the demonstrations resampled to this step (seconds, if it
#: is longer than theirs): 25 Hz keeps every shape a person drags (the browser sends 20-60
#: updates a second) at a quarter of the cost of 100 Hz.
HELDOUT_STEP = 0.04
#: "reproduction": K is the smallest whose score is within this share of the best ...
REL_TOL = 0.1
#: ... plus this (in units of the demonstrations' extent: 0.5 %, 2.5 mm on a 50 cm motion).
ABS_TOL = 0.005
#: "reproduction": a K reproduces the demonstrations when each one's error is at most this
#: (a share of the extent: 1.5 cm of path and end together on a 50 cm motion).
PASS = 0.03
#: "reproduction": the search stops once the chosen K stayed the choice over this many more
#: candidates ...
SETTLED = 3
#: ... and each of its reproductions is within this share of the extent beyond its
#: demonstration's own distance to the nearest other one (:func:`enough`; where demonstrations
#: differ, e.g. in the hand's turn at the end, no reproduction from one's start can beat that).
SETTLED_WITHIN = 0.06
#: "reproduction": each candidate's Baum-Welch stops after this many iterations, unless the
#: caller gives ``max_iter``; the model scored is the model returned (early stopping: the
#: criterion judges the model's reproductions, not its likelihood). Measured on the person suite:
#: every reproduction still arrives (288/288) and K = 12 is never chosen, LASA 1.07x the floor
#: (1.08x converged), and from the end of the eighth of 8 drags with the hand's orientation to the
#: final model 0.43 s against 0.67 s. Fitting the chosen K to convergence afterwards instead lost
#: 22 of 288 arrivals: the converged model is not the one that was scored.
SEARCH_MAX_ITER = 30
#: The regularisation of the fits made here (``reg`` of :class:`HMM`: this share of each
#: coordinate's variance is added to every covariance) unless the caller gives one: three
#: times HMM's default. Measured on person-like drags: with 1e-3 (HMM's default) six of 48
#: sets of two-variant demonstrations brought every reproduction to rest only with K = 12;
#: more breadth keeps a state's velocity field from resting on the way (docs/benchmarks.md).
REG = 3e-3
#: "reproduction": a candidate whose model leaves a reproduction short of rest is refitted
#: with this regularisation (1e-2 for every fit lost LASA's detail: median DTW 1.12x the floor).
STALL_REG = 1e-2
#: Labels of the criteria's curves (the page shows the criterion used).
LABELS = {"bic": "BIC", "bic-effective": "BIC (effective samples)", "bic-resampled": "BIC (resampled)",
          "heldout": "held-out -2 log L", "heldout-reproduction": "held-out reproduction error",
          "reproduction": "reproduction error (share of the motion's extent)"}


def check_criterion(criterion: str) -> str:
    if criterion not in CRITERIA:
        raise ValueError(f"unknown criterion {criterion!r}; choose one of {', '.join(CRITERIA)}")
    return criterion


@dataclass
class Prepared:
    """What a criterion needs, computed once for every candidate K: the ``fits`` to make, as
    ``(train, test)`` pairs of demonstration lists (``test`` None: the score is on ``train``),
    the correlation time ``tau`` and the reproduction settings of "heldout-reproduction"."""

    criterion: str
    fits: list[tuple[list[np.ndarray], list[np.ndarray] | None]]
    tau: float = 1.0
    n_samples: int = 0
    pos_dims: list[int] = field(default_factory=list)
    vel_dims: list[int] = field(default_factory=list)
    dt: float = 0.01
    note: str = ""
    subset: bool = False  # the fits are of a share of the demonstrations, not of all
    spread: np.ndarray | None = None  # "reproduction": each one's distance to its nearest other one


def prepare(demos: Sequence[np.ndarray], criterion: str, *, dt: float = 0.01) -> Prepared:
    """The fits and constants of ``criterion`` for ``demos`` (checked ``(T_m, 2P)`` arrays ``[x, dx]``)."""
    check_criterion(criterion)
    demos = list(demos)
    p = demos[0].shape[1] // 2
    base = dict(n_samples=int(sum(len(d) for d in demos)), pos_dims=list(range(p)),
                vel_dims=list(range(p, 2 * p)), dt=float(dt))
    if criterion in ("heldout", "heldout-reproduction") and len(demos) < 2:
        criterion, note = "bic-effective", "one demonstration: nothing to hold out, BIC with effective samples"
    else:
        note = ""
    tau = correlation_time(demos) if criterion in ("bic-effective", "bic-resampled") else 1.0
    subset = False
    if criterion in ("bic", "bic-effective"):
        fits = [(demos, None)]
    elif criterion == "bic-resampled":
        stride = max(int(round(tau)), 1)
        fits = [([d[::stride] for d in demos], None)]
    elif criterion == "reproduction":
        # Many demonstrations: the search runs on an even share of each motion alternative
        # (its models then are not the final one: the chosen K is fitted to all).
        chosen = demos if len(demos) <= MAX_SELECTION_DEMOS else per_group(demos, MAX_SELECTION_DEMOS)
        fits = [(chosen, chosen)]
        subset = len(chosen) < len(demos)
        base["spread"] = neighbour_errors(chosen, base["pos_dims"])
    else:
        stride = max(int(round(HELDOUT_STEP / dt)), 1)
        fits = folds([d[::stride] for d in demos])
        base["dt"] = float(dt) * stride
    return Prepared(criterion, fits, tau, note=note, subset=subset, **base)


@dataclass
class Scored:
    """A candidate K scored: ``score`` (lower is better), the ``model`` of all demonstrations
    when the criterion fitted it (else None), and for "reproduction" whether every
    demonstration was reproduced within :data:`PASS` (``passed``) and how many reproductions
    never came to rest (``unrested``)."""

    score: float
    model: HMM | None = None
    passed: bool = False
    unrested: int = 0
    reg: float | None = None      # the regularisation of the scored fit, when not the given one
    worst: float = np.inf         # "reproduction": the largest error of one reproduction beyond its
    #                               demonstration's distance to the nearest other one


def score_candidate(prepared: Prepared, k: int, hmm_kwargs: dict[str, Any],
                    callback: Callable[[int, float], None] | None = None) -> Scored:
    """The criterion's score of K states (see :class:`Scored`), summed over its fits. Raises
    ``ValueError`` when K does not suit the data."""
    total, model, passed, unrested, reg, worst = 0.0, None, False, 0, None, np.inf
    for train, test in prepared.fits:
        m = HMM(k, **hmm_kwargs).fit(train, callback=callback)
        part = _score_model(prepared, m, train, test)
        part = _unstalled(prepared, k, hmm_kwargs, part, train, test, callback)
        total += part.score
        passed, unrested, reg, worst = part.passed, part.unrested, part.reg, part.worst
        if part.model is not None and not prepared.subset:
            model = part.model
    if not np.isfinite(total):
        raise ValueError("non-finite score")
    return Scored(float(total), model, passed, unrested, reg=reg, worst=worst)


def _unstalled(prepared: Prepared, k: int, hmm_kwargs: dict[str, Any], scored: Scored, train: list[np.ndarray],
               test: list[np.ndarray] | None, callback: Callable[[int, float], None] | None = None) -> Scored:
    """"reproduction": ``scored``, or when some of its reproductions never came to rest, the
    refit with :data:`STALL_REG` if more of that one's come to rest (``model`` is the fit)."""
    reg = hmm_kwargs.get("reg", REG)
    if prepared.criterion != "reproduction" or not scored.unrested or reg >= STALL_REG:
        return scored
    try:
        m = HMM(k, **{**hmm_kwargs, "reg": STALL_REG}).fit(train, callback=callback)
    except ValueError:
        return scored
    refit = _score_model(prepared, m, train, test)
    refit.reg = STALL_REG
    return refit if (refit.unrested, refit.score) < (scored.unrested, scored.score) else scored


def _score_model(prepared: Prepared, m: HMM, train: list[np.ndarray], test: list[np.ndarray] | None,
                 bic: float | None = None) -> Scored:
    """One fit's share of the score; ``model`` is ``m`` where it is a model of all demonstrations."""
    c = prepared.criterion
    if c == "bic":
        return Scored(float(m.bic(train) if bic is None else bic), m)
    if c == "bic-effective":
        n_eff = max(prepared.n_samples / prepared.tau, 2.0)
        return Scored(float(-2.0 * m.score(train) * n_eff / prepared.n_samples + m.n_parameters * np.log(n_eff)), m)
    if c == "bic-resampled":
        return Scored(float(m.bic(train)))
    if c == "heldout":
        return Scored(float(-2.0 * m.score(test)))
    errors = reproduction_errors(m, train, test, prepared)
    if c == "heldout-reproduction":
        return Scored(float(np.sum(errors)))
    beyond = errors if prepared.spread is None else errors - prepared.spread
    return Scored(float(np.mean(errors)), m, bool(np.all(errors <= PASS)), int(np.sum(errors >= NOT_AT_REST)),
                  worst=float(np.max(beyond)))


def choose(scores: dict[int, float], criterion: str, passed: Iterable[int] = (),
           unrested: dict[int, int] | None = None) -> int:
    """The K a criterion picks from its ``scores {K: score}``: the lowest score, or for
    "reproduction" the smallest K that ``passed`` (reproduced every demonstration within
    :data:`PASS`), else, among the K whose reproductions came to rest most often
    (``unrested {K: count}``), the smallest within :data:`REL_TOL` + :data:`ABS_TOL` of the
    lowest score."""
    best = min(scores, key=scores.get)
    if criterion != "reproduction":
        return best
    passed = [k for k in passed if k in scores]
    if passed:
        return min(passed)
    unrested = unrested or {}
    fewest = min(unrested.get(k, 0) for k in scores)
    pool = {k: v for k, v in scores.items() if unrested.get(k, 0) == fewest}
    best = min(pool, key=pool.get)
    limit = pool[best] * (1.0 + REL_TOL) + ABS_TOL
    return min(k for k, v in pool.items() if v <= limit)


def enough(criterion: str, candidates: Sequence[int], done: Iterable[int], scores: Mapping[int, float],
           passed: Iterable[int] = (), unrested: Mapping[int, int] | None = None,
           worst: Mapping[int, float] | None = None) -> bool:
    """Whether a search up from small K can stop, the ``done`` candidates scored (``scores``,
    ``passed``, ``unrested`` as in :func:`choose`; ``worst {K: the largest error of one of its
    reproductions}``). The other criteria never stop early; "reproduction" stops

    - at a K that ``passed`` once every smaller candidate is done, or
    - once the K it would choose now (:func:`choose`) reproduces every demonstration within
      :data:`SETTLED_WITHIN` (beyond that demonstration's distance to its nearest neighbour)
      and every candidate below it and the :data:`SETTLED` above it are done: more states did
      not change the choice.

    (Measured: the second rule scores 8 of 12 candidates where 5 states are chosen, 415 of 576
    on the person suite, where all 288 reproductions still arrive; with the search's early EM
    stop it chooses the same K as scoring every converged candidate on 18 of LASA's 26 shapes
    and 38 of the person suite's 48 sets, LASA's median DTW at 1.07x the demonstrations' floor
    against 1.08x. With 6 %
    of the extent alone, the orientation's ends, which differ by 0.1 rad between demonstrations,
    kept every search to 12.
    Without the bound on the chosen K's errors, two variants' chains of one state each, resting
    early and far, stopped the search at K = 2; stopping after one more state with every
    reproduction within 8 % of the extent raised LASA's median DTW to 1.41x, and after two more
    states within 6 % to 1.34x.)"""
    limit = horizon(criterion, candidates, scores, passed, unrested, worst)
    done = set(done)
    return limit < np.inf and all(j in done for j in candidates if j <= limit)


def horizon(criterion: str, candidates: Sequence[int], scores: Mapping[int, float], passed: Iterable[int] = (),
            unrested: Mapping[int, int] | None = None, worst: Mapping[int, float] | None = None) -> float:
    """The largest K that :func:`enough` may still need scored unless the choice changes: below
    the smallest K that passed, or the :data:`SETTLED` candidates above the choice (inf when
    neither rule can stop the search yet)."""
    passed = list(passed)
    if criterion != "reproduction" or not scores:
        return np.inf
    if passed:
        return min(passed)
    chosen = choose(dict(scores), criterion, passed, unrested)
    if (worst or {}).get(chosen, np.inf) > SETTLED_WITHIN:
        return np.inf
    above = [j for j in sorted(candidates) if j > chosen][:SETTLED]
    return float(above[-1]) if above else float(chosen)


def _score(prepared: Prepared, k: int, hmm_kwargs: dict[str, Any], model: HMM | None = None,
           bic: float | None = None) -> Scored:
    """:func:`score_candidate`, reusing ``model`` (K states fitted to all demonstrations before,
    with its ``bic``) where the criterion scores that model."""
    if model is not None and prepared.criterion in ("bic", "bic-effective", "reproduction"):
        train, test = prepared.fits[0]
        scored = _score_model(prepared, model, train, test, bic)
        scored.model = model
        return _unstalled(prepared, k, hmm_kwargs, scored, train, test)
    scored = score_candidate(prepared, k, hmm_kwargs)
    if scored.model is None and model is not None:
        scored.model = model
    return scored


def fit_candidate(args: tuple) -> tuple[int, Scored | str]:
    """Score one candidate: ``(prepared, K, hmm_kwargs[, step]) -> (K, Scored or error message)``
    (``prepared`` from :func:`prepare`). ``step(iteration, log_likelihood)``, when given, is
    called after every EM iteration (it may raise to stop the fit). A module-level function so
    that a process pool's ``map`` can run candidates in parallel."""
    prepared, k, kwargs, *step = args
    try:
        return k, score_candidate(prepared, k, kwargs, callback=step[0] if step else None)
    except ValueError as exc:
        return k, str(exc)


def select_n_states(demos: Sequence[np.ndarray], candidates: Iterable[int] = CANDIDATES, *,
                    criterion: str = DEFAULT_CRITERION, dt: float = 0.01,
                    on_iteration: Callable[[int, int, float], None] | None = None,
                    on_fit: Callable[[int, HMM | str | None, float], None] | None = None,
                    cancel: Callable[[], None] | None = None, fitted: Mapping[int, Outcome] | None = None,
                    map: Callable[..., Iterator] = map, preview: int | None = None,
                    on_preview: Callable[[HMM], None] | None = None, **hmm_kwargs) -> tuple[HMM, dict[int, float]]:
    """Fit one HMM per candidate K, score it by ``criterion`` (:data:`CRITERIA`; "bic" is the
    paper's), keep the one the criterion picks (:func:`choose`).

    ``demos``: ``(T_m, 2P)`` arrays ``[x, dx]``, or one ``(T, 2P)`` array (checked once, before
    any fit); ``dt`` their step (seconds; the reproduction criteria roll out with it).

    Returns the chosen K's model fitted to all demonstrations and ``{K: score}`` for every
    candidate that could be fitted and was scored, in increasing K ("reproduction" stops at
    the first K that reproduces every demonstration, or once more states no longer change
    its choice, :func:`enough`; the UI draws this curve; lower is better). Fits use ``reg`` =
    :data:`REG` (and with "reproduction" ``max_iter`` = :data:`SEARCH_MAX_ITER`) unless
    ``hmm_kwargs`` give it. A K that the data cannot support (more states
    than distinct samples, a degenerate covariance) is left out.

    Hooks (the app's progress bar and its cancel button): ``on_iteration(K, iteration,
    log_likelihood)`` after every EM iteration; ``on_fit(K, model of all demonstrations (None:
    the criterion fitted none) or error message, score)`` when a candidate is done;
    ``cancel()`` before every fit and every iteration, which stops the search by raising.
    ``preview``, a candidate K, is fitted first, to all demonstrations, in this process (while a
    ``map`` that starts at once fits the others), and ``on_preview(model)`` gets that model
    before it is scored: a quick model to show while the search runs.
    ``fitted`` holds models of all demonstrations fitted before, ``{K: (model or error message,
    bic)}``: they are not fitted again (nor reported); a criterion that scores that model
    ("bic" by the given BIC, "bic-effective", "reproduction") scores it, the others use it as
    the final model if K is chosen. ``map`` runs the candidates (e.g. ``executor.map`` of a
    process pool to use every core, then without ``on_iteration`` and ``cancel``; the builtin
    runs them in turn; "reproduction" consumes its results in increasing K and stops as
    :func:`enough` says, closing it if it has ``close``; a result with ``hold_beyond(K)`` is told,
    before each one is read, the largest K the search may still need, :func:`horizon`).
    """
    demos = check_demos(demos)
    hmm_kwargs = {"reg": REG, **({"max_iter": SEARCH_MAX_ITER} if criterion == "reproduction" else {}), **hmm_kwargs}
    ks = sorted({int(k) for k in candidates})
    if not ks:
        raise ValueError("no candidate numbers of states given: pass e.g. candidates=teach_app.model.CANDIDATES (1 to 12)")
    prepared = prepare(demos, criterion, dt=dt)
    fitted = dict(fitted or {})
    scores: dict[int, float] = {}
    models: dict[int, HMM | None] = {}
    regs: dict[int, float] = {}
    errors: list[str] = []
    passed: list[int] = []
    unrested: dict[int, int] = {}
    worst: dict[int, float] = {}
    done: set[int] = set()  # candidates scored, or that could not be fitted

    def take(k: int, scored: Scored | str, report: bool) -> None:
        done.add(k)
        if isinstance(scored, str):
            errors.append(f"K={k}: {scored}")
            if report and on_fit is not None:
                on_fit(k, scored, float("nan"))
            return
        scores[k], models[k], unrested[k] = scored.score, scored.model, scored.unrested
        worst[k] = scored.worst
        if scored.reg is not None:
            regs[k] = scored.reg
        if scored.passed:
            passed.append(k)
        if report and on_fit is not None:
            on_fit(k, scored.model, scored.score)

    # Candidates fitted before (the preview's) are scored first: a rollout, no fit. The fresh
    # ones are fitted in increasing K; "reproduction" stops at the first that passes (and
    # needs none above a fitted one that passed). ``map`` may run them ahead in parallel.
    for k in ks:
        if k in fitted:
            model, bic = fitted[k]
            if isinstance(model, str):
                take(k, model, report=False)
                continue
            try:
                take(k, _score(prepared, k, hmm_kwargs, model, bic), report=False)
            except ValueError as exc:
                take(k, str(exc), report=False)
    limit = min(passed, default=np.inf) if prepared.criterion == "reproduction" else np.inf
    fresh = [k for k in ks if k not in fitted and k < limit]
    early = preview if preview in fresh else None
    results = iter(map(fit_candidate, _jobs(prepared, [k for k in fresh if k != early], hmm_kwargs, on_iteration,
                                            cancel)))
    try:
        if early is not None:  # fitted here while ``map`` may have started on the others
            _preview(prepared, demos, early, hmm_kwargs, on_iteration, cancel, on_preview, take)
        hold = getattr(results, "hold_beyond", None)  # (a map that may run ahead is told how far)
        while not enough(prepared.criterion, ks, done, scores, passed, unrested, worst):
            if hold is not None:
                hold(horizon(prepared.criterion, ks, scores, passed, unrested, worst))
            try:
                k, scored = next(results)
            except StopIteration:
                break
            take(k, scored, report=True)
    finally:
        close = getattr(results, "close", None)  # a generator's pending work is dropped
        if close is not None:
            close()
    if not scores:
        raise ValueError("no candidate number of states could be fitted: " + "; ".join(errors))
    best = choose(scores, prepared.criterion, passed, unrested)
    model = models[best]
    if model is None:
        known = fitted.get(best, ("", 0.0))[0]
        model = known if isinstance(known, HMM) else HMM(best, **{**hmm_kwargs, "reg": regs.get(best, hmm_kwargs["reg"])}).fit(demos)
    return model, {k: scores[k] for k in sorted(scores)}


def _preview(prepared: Prepared, demos: list[np.ndarray], k: int, hmm_kwargs: dict[str, Any],
             on_iteration: Callable[[int, int, float], None] | None, cancel: Callable[[], None] | None,
             on_preview: Callable[[HMM], None] | None, take: Callable[[int, Scored | str, bool], None]) -> None:
    """Fit K states to all demonstrations, hand the model to ``on_preview``, then score it."""
    if cancel is not None:
        cancel()
    try:
        model = HMM(k, **hmm_kwargs).fit(demos, callback=functools.partial(_step, k, on_iteration, cancel))
    except ValueError as exc:
        take(k, str(exc), True)
        return
    if on_preview is not None:
        on_preview(model)
    try:
        take(k, _score(prepared, k, hmm_kwargs, model), True)
    except ValueError as exc:
        take(k, str(exc), True)


def _jobs(prepared: Prepared, ks: list[int], hmm_kwargs: dict[str, Any],
          on_iteration: Callable[[int, int, float], None] | None, cancel: Callable[[], None] | None) -> Iterator[tuple]:
    """The arguments of :func:`fit_candidate`, one K at a time (``cancel()`` before each)."""
    for k in ks:
        if cancel is not None:
            cancel()
        hooked = on_iteration is not None or cancel is not None
        yield (prepared, k, hmm_kwargs, functools.partial(_step, k, on_iteration, cancel)) if hooked \
            else (prepared, k, hmm_kwargs)


def _step(k: int, on_iteration: Callable[[int, int, float], None] | None, cancel: Callable[[], None] | None,
          iteration: int, log_likelihood: float) -> None:
    if cancel is not None:
        cancel()
    if on_iteration is not None:
        on_iteration(k, iteration, log_likelihood)
