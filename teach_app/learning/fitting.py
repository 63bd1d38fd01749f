"""The fit behind the app's learning: one task-parameterized HMM over the landmark frames (the
default, :mod:`teach_app.learning.landmark_models`), or one HMM per frame, K chosen or fixed.

:func:`fit_frames` is pure (no processes, no threads): progress through a callback,
cancellation through a polled callable, a quick preview model before the search for K, and
every failure of a frame turned into a :class:`FitResult` that says why. The search over K is
:func:`teach_app.model.select_n_states` by a criterion of :mod:`teach_app.model.selection`
(the default, or the paper's "bic"), with its progress and cancel hooks.
:mod:`teach_app.learning` runs it in a background process; :func:`store_results` puts a finished
fit's models into a session, as the teaching page does; :func:`fit_session` does both at once
(``teach-app fit``, the experiments).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from teach_app.model import CANDIDATES, HMM, select_n_states
from teach_app.model.selection import DEFAULT_CRITERION, SEARCH_MAX_ITER, check_criterion
from teach_app.session import ModelRecord, Session
from teach_app.learning.training_data import WORLD, FrameData, frame_data, session_frames
from teach_app.learning.landmark_models import DEFAULT_FUSION, PER_FRAME, TP_HMM, check_fusion_name, fit_tp, tp_frames

#: Hyper-parameters of :class:`teach_app.model.HMM` that a fit may set.
HMM_OPTIONS = ("max_iter", "tol", "reg", "init", "left_to_right", "random_state")


class FitCancelled(Exception):
    """Raised out of :func:`fit_frames` when its ``cancel()`` returns True."""


def _learned(name: str, doc: str) -> property:
    return property(lambda self: None if self.learned is None else getattr(self.learned, name), doc=doc)


@dataclass
class FitResult:
    """The model learned in one frame, or why there is none.

    Attributes:
        frame: landmark name or "world".
        learned: the model as the session stores it (:class:`ModelRecord`: the HMM's arrays,
            its finals, and the fit's settings: dims, dt, effector, orientation reference, HMM
            options, how K was chosen (``chosen_by``: the criterion, or "fixed"; ``criterion``
            names the curve ``bic``: the chosen criterion's ``{K: score}``, lower is better),
            ``log_likelihoods``, candidates that failed, notes on left-out demonstrations,
            seconds); None when the fit failed.
        error: a message for the user when no model could be fitted, else None.
        provisional: a quick preview (K fixed) delivered while the BIC search goes on.
        context: the settings of a fit that failed (a model's are ``learned.settings``).

    ``priors``, ``trans``, ``means``, ``covs``, ``finals`` (``(K,)``, ``(K, K)``, ``(K, D)``,
    ``(K, D, D)``, ``(K,)``) are the learned model's, None when the fit failed.
    """

    frame: str
    learned: ModelRecord | None = None
    error: str | None = None
    provisional: bool = False
    context: dict[str, Any] = field(default_factory=dict)

    priors = _learned("priors", "``(K,)`` initial state probabilities")
    trans = _learned("trans", "``(K, K)`` transition probabilities")
    means = _learned("means", "``(K, D)`` state means")
    covs = _learned("covs", "``(K, D, D)`` state covariances")
    finals = _learned("finals", "``(K,)`` where the demonstrations end")
    ends = _learned("ends", "``(K, D)`` where the demonstrations ended per state (the reproduction's goal)")

    @property
    def ok(self) -> bool:
        return self.error is None and self.learned is not None

    @property
    def settings(self) -> dict[str, Any]:
        return self.learned.settings if self.learned is not None else self.context

    @property
    def n_states(self) -> int:
        """The K used (0 when the fit failed)."""
        return 0 if self.learned is None else len(self.learned.priors)

    @property
    def bic(self) -> dict[int, float]:
        """``{K: bic}`` for every candidate that could be fitted."""
        return {int(k): float(v) for k, v in self.settings.get("bic", {}).items()}

    @property
    def log_likelihoods(self) -> list[float]:
        """The EM log-likelihood curve of the chosen model, one per iteration."""
        return [float(v) for v in self.settings.get("log_likelihoods", [])]

    def model(self) -> HMM:
        """The fitted :class:`HMM` (raises ``ValueError`` with the error of a failed fit)."""
        return self.record().hmm()

    def record(self) -> ModelRecord:
        """The :class:`ModelRecord` to store with ``session.set_model(frame, ...)`` (raises
        ``ValueError`` with the error of a failed fit)."""
        if not self.ok:
            raise ValueError(f"frame {self.frame!r} has no model: {self.error}")
        return self.learned

    @classmethod
    def from_record(cls, frame: str, record: ModelRecord) -> FitResult:
        """The result of a stored model (e.g. one loaded with a session)."""
        return cls(frame, record)


def fit_frames(source: Session | FrameData | Sequence[FrameData], *, n_states: int | None = None,
               candidates: Iterable[int] = CANDIDATES, progress: Callable[[dict], None] | None = None,
               cancel: Callable[[], bool] | None = None, preview_states: int | None = None,
               on_preview: Callable[[dict[str, FitResult]], None] | None = None, orientation: bool = False,
               criterion: str = DEFAULT_CRITERION, fusion: str = DEFAULT_FUSION,
               map: Callable[..., Iterator] = map,
               **hmm_options: Any) -> dict[str, FitResult]:
    """Fit the frames' model; returns ``{frame: FitResult}`` in frame order.

    ``fusion`` "tp-hmm" (default): landmark frames of one effector get one task-parameterized
    HMM (:func:`teach_app.learning.landmark_models.fit_tp`: K = ``n_states``, by BIC with
    ``criterion="bic"``, else its default :data:`~teach_app.learning.landmark_models.TP_STATES`;
    no preview), stored as
    one record per frame; "per-frame" (the paper's), a session with nothing to fuse (the
    "world" frame, one landmark) and one that a TP-HMM cannot learn (landmarks of different
    effectors), one HMM per frame:

    ``source`` is a session (its frames by :func:`teach_app.learning.training_data.session_frames`, with
    ``orientation`` as in :func:`teach_app.learning.training_data.frame_data`) or prepared frame data.
    ``n_states=None`` picks K over ``candidates`` by ``criterion`` (see
    :mod:`teach_app.model.selection`; "bic" is the paper's); an int fixes it. ``hmm_options`` go
    to :class:`HMM` (see :data:`HMM_OPTIONS`).

    Preview: with K chosen, ``preview_states`` and ``on_preview``, every frame is first fitted
    with ``preview_states`` states and ``on_preview({frame: FitResult})`` gets those results
    (``provisional=True``) before the search (which reuses that fit): a quick model to draw
    while the search runs.

    ``map`` runs the sweep's candidates (:func:`select_n_states`'s hook: the learner's worker
    passes one that shares the candidates with a helper process).

    ``progress(info)`` gets small dicts: ``phase`` ("bic" or "em"), ``frame``, ``K``,
    ``iteration``, ``log_likelihood``, ``fraction`` (0..1 over the whole job); when a K is
    done also ``bic`` (or ``error``). ``cancel()`` is polled at every EM iteration; when it
    returns True, :class:`FitCancelled` is raised. Every other failure of a frame (too little
    data, degenerate data, bad options) becomes a :class:`FitResult` with ``error`` set.
    """
    unknown = set(hmm_options) - set(HMM_OPTIONS)
    if unknown:
        raise TypeError(f"unknown HMM options {sorted(unknown)}; use {', '.join(HMM_OPTIONS)}")
    items = frame_items(source, orientation)
    try:
        check_fusion_name(fusion)
        check_criterion(criterion)
        ks = [check_n_states(n_states)] if n_states is not None else sorted({check_n_states(k) for k in candidates})
        preview = None if n_states is not None or on_preview is None or preview_states is None \
            else check_n_states(preview_states)
    except ValueError as exc:
        return {it.frame: FitResult(it.frame, error=str(exc)) for it in items}
    if not ks:
        return {it.frame: FitResult(it.frame, error="no candidate number of states given") for it in items}
    frames = [it for it in items if isinstance(it, FrameData)]
    aligned, why = tp_frames(frames) if fusion == TP_HMM else (None, None)
    if aligned is not None:
        fitted = fit_tp(aligned, n_states=n_states, criterion=criterion, progress=progress, cancel=cancel,
                        **hmm_options)
        return {it.frame: it if isinstance(it, FitResult) else fitted[it.frame] for it in items}
    if fusion == TP_HMM and len(frames) > 1:  # asked for, but it cannot learn these frames: say why
        frames = [replace(f, notes=[*f.notes, f"not one task-parameterized model: {why}"]) for f in frames]
        items = [next((f for f in frames if f.frame == it.frame), it) if isinstance(it, FrameData) else it
                 for it in items]
    # One frame: the preview is fitted inside its search, while the search's other processes
    # start on the other candidates; several: every frame's preview first, then the searches.
    first = [preview] if preview is not None and len(frames) > 1 else []
    job = _Job(criterion if n_states is None else None, hmm_options, progress, cancel, map)
    if len(frames) > 1 and frames[0].frame != WORLD:  # landmark frames: say how they are fused
        job.extra = {"fusion": PER_FRAME}
    for f in frames:
        job.plan(f, first)
    for f in frames:
        job.plan(f, [k for k in ks if k not in first])
    if first:
        on_preview({f.frame: job.select(f, first, provisional=True) for f in frames})
    inside = preview if preview is not None and len(frames) == 1 else None
    fitted = {f.frame: job.select(f, ks, preview=inside, on_preview=None if inside is None else
                                  lambda model, f=f: on_preview({f.frame: job.provisional(f, model)}))
              for f in frames}
    return {it.frame: it if isinstance(it, FitResult) else fitted[it.frame] for it in items}


def fit_session(session: Session, *, n_states: int | None = None, candidates: Iterable[int] = CANDIDATES,
                orientation: bool | None = None, fusion: str = DEFAULT_FUSION,
                **hmm_options: Any) -> dict[str, FitResult]:
    """Fit every frame of ``session``'s enabled demonstrations (:func:`fit_frames`) and make
    ``session.models`` the models that could be fitted (:func:`store_results`, as the teaching
    page does: a frame that is gone or whose fit failed loses its old model); returns
    ``{frame: FitResult}`` (failed ones say why). ``orientation`` None: as the robot's rig.toml
    says (its ``[learning]``, the page's default too: the WAM's racket learns it)."""
    if orientation is None:
        from teach_app.robot.config import load_rig_config

        orientation = load_rig_config(session.robot).learning.orientation
    results = fit_frames(session, n_states=n_states, candidates=candidates, orientation=orientation, fusion=fusion,
                         **hmm_options)
    store_results(session, results)
    return results


def store_results(session: Session, results: Mapping[str, FitResult]) -> None:
    """Make ``session.models`` the models of a finished fit ``{frame: FitResult}``: a frame's
    model is replaced by its new one; a frame whose fit failed, or that is not in ``results``
    (its landmark is no longer in the enabled demonstrations), loses its old model, so that no
    stale model is reproduced. ``results`` are final ones, not previews."""
    for frame in list(session.models):
        if frame not in results:
            del session.models[frame]
    for frame, result in results.items():
        if result.ok:
            session.set_model(frame, result.record())
        else:
            session.models.pop(frame, None)


def frame_items(source: Session | FrameData | Sequence[FrameData], orientation: bool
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


def check_n_states(k: Any) -> int:
    """``k`` as an int number of states; a ``ValueError`` says what is wrong."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"the number of states must be a positive integer, not {k!r}")
    return int(k)


class _Job:
    """The (frame, K) fits of one call of :func:`fit_frames`, in order, and their outcomes.

    For the progress fraction each fit weighs K (its EM cost grows with K)."""

    def __init__(self, criterion: str | None, hmm_options: dict[str, Any], progress: Callable[[dict], None] | None,
                 cancel: Callable[[], bool] | None, map: Callable[..., Iterator] = map) -> None:
        self.map = map  # runs the sweep's candidates (select_n_states's hook)
        self.criterion = criterion  # None: K fixed (each fit scored by its BIC)
        self.phase = "bic" if criterion is not None else "em"
        self.hmm_options, self.progress, self.cancel = hmm_options, progress, cancel
        self.max_iter = max(int(hmm_options.get("max_iter", 100)), 1)
        self.start: dict[tuple[str, int], float] = {}  # (frame, K) -> weight of the fits before
        self.total = 0.0
        self.fraction = 0.0  # the largest share of the job reported done
        self.outcomes: dict[tuple[str, int], tuple[HMM | str, float]] = {}  # (frame, K) -> (model or error, BIC)
        self.seconds: dict[str, float] = {}
        self.extra: dict[str, Any] = {}  # settings every record of this job holds

    def plan(self, data: FrameData, ks: list[int]) -> None:
        for k in ks:
            self.start[(data.frame, k)] = self.total
            self.total += k

    def _report(self, data: FrameData, k: int, iteration: int, **info: Any) -> None:
        if self.progress is not None:
            done = self.start[(data.frame, k)] + k * min(iteration / self.max_iter, 1.0)
            # Never backwards: a search's processes fit candidates out of order.
            self.fraction = max(self.fraction, min(done / self.total, 1.0))
            self.progress(dict(phase=self.phase, frame=data.frame, K=k, iteration=iteration,
                               fraction=self.fraction, **info))

    def _check_cancel(self) -> None:
        if self.cancel is not None and self.cancel():
            raise FitCancelled

    def select(self, data: FrameData, ks: list[int], provisional: bool = False, preview: int | None = None,
               on_preview: Callable[[HMM], None] | None = None) -> FitResult:
        """The fit of ``data`` with the K of ``ks`` the criterion picks (a preview or a fixed K:
        the paper's BIC of its one fit), by :func:`select_n_states` (``preview``, ``on_preview``:
        its preview); a K fitted to all demonstrations before (a preview's) is not fitted again."""
        criterion = self.criterion if self.criterion is not None and not provisional else "bic"
        options = dict(self.hmm_options)
        if provisional and self.criterion == "reproduction":  # fitted as the search would (it reuses it)
            options.setdefault("max_iter", SEARCH_MAX_ITER)

        def fitted(k: int, model: HMM | str | None, score: float) -> None:
            if isinstance(model, str):
                self.outcomes[(data.frame, k)] = (model, score)
                self._report(data, k, self.max_iter, error=model)
                return
            if model is not None:  # a model of all demonstrations, reusable (with its BIC; None: computed if needed)
                self.outcomes[(data.frame, k)] = (model, score if criterion == "bic" else None)
            self._report(data, k, self.max_iter, bic=score, **({} if model is None else {"n_iter": model.n_iter_}))

        start = time.perf_counter()
        try:
            best, bic = select_n_states(
                data.demos, ks, criterion=criterion, dt=data.dt,
                on_iteration=lambda k, i, ll: self._report(data, k, i, log_likelihood=ll),
                on_fit=fitted, cancel=self._check_cancel, map=self.map, preview=preview, on_preview=on_preview,
                **options,
                fitted={k: self.outcomes[(data.frame, k)] for k in ks if (data.frame, k) in self.outcomes})
        except ValueError as exc:  # no K could be fitted, or the demonstrations were refused before any
            for k in ks:
                if (data.frame, k) not in self.outcomes:
                    fitted(k, str(exc), float("nan"))
            best, bic = None, {}
        self.seconds[data.frame] = self.seconds.get(data.frame, 0.0) + time.perf_counter() - start
        return self.result(data, ks, best, bic, provisional)

    def provisional(self, data: FrameData, model: HMM) -> FitResult:
        """A preview's result: ``model`` with its BIC, as a fixed K's fit would give it."""
        return self.result(data, [model.n_states], model, {model.n_states: float(model.bic(data.demos))}, True)

    def result(self, data: FrameData, ks: list[int], best: HMM | None, bic: dict[int, float],
               provisional: bool) -> FitResult:
        failed = {str(k): m for k in ks if isinstance(m := self.outcomes.get((data.frame, k), ("",))[0], str) and m}
        chosen = self.criterion is not None and not provisional
        settings = {
            "frame": data.frame, "effector": data.effector, "pos_dims": list(data.pos_dims),
            "vel_dims": list(data.vel_dims), "dt": float(data.dt), "orientation": data.orientation,
            "reference": None if data.reference is None else np.asarray(data.reference, dtype=float).tolist(),
            "chosen_by": self.criterion if chosen else "fixed", "criterion": self.criterion if chosen else "bic",
            "candidates": list(ks), "failed": failed, "hmm": dict(self.hmm_options),
            "demonstrations": list(data.names), "notes": list(data.notes), "n_samples": data.n_samples,
            "seconds": self.seconds.get(data.frame, 0.0), **self.extra,
        }
        if best is None:
            reasons = "; ".join(f"K={k}: {msg}" for k, msg in failed.items())
            return FitResult(data.frame, error=f"no model could be fitted in frame {data.frame!r} ({reasons})",
                             provisional=provisional, context=settings)
        # "reg": the regularisation the model was fitted with (the selection's REG or STALL_REG).
        settings.update(reg=float(best.reg), n_states=best.n_states, n_iter=best.n_iter_, converged=bool(best.converged_),
                        bic={str(k): b for k, b in bic.items()}, log_likelihoods=list(best.log_likelihoods_))
        return FitResult(data.frame, ModelRecord.from_model(best, **settings), provisional=provisional)
