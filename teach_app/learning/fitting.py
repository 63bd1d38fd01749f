"""The fit behind the app's learning: one HMM per landmark frame, K by BIC or fixed.

:func:`fit_frames` is pure (no processes, no threads): progress through a callback,
cancellation through a polled callable, a quick preview model before the BIC search, and every
failure of a frame turned into a :class:`FitResult` that says why.
:mod:`teach_app.learning` runs it in a background process; :func:`store_results` puts a finished
fit's models into a session, as the teaching page does.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teach_app.model import HMM
from teach_app.session import ModelRecord, Session
from teach_app.learning.training_data import FrameData, frame_data, session_frames

#: Hyper-parameters of :class:`teach_app.model.HMM` that a fit may set.
HMM_OPTIONS = ("max_iter", "tol", "reg", "init", "left_to_right", "random_state")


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


def fit_frames(source: Session | FrameData | Sequence[FrameData], *, n_states: int | None = None,
               candidates: Iterable[int] = range(1, 13), progress: Callable[[dict], None] | None = None,
               cancel: Callable[[], bool] | None = None, preview_states: int | None = None,
               on_preview: Callable[[dict[str, FitResult]], None] | None = None, orientation: bool = False,
               **hmm_options: Any) -> dict[str, FitResult]:
    """Fit one HMM per frame; returns ``{frame: FitResult}`` in frame order.

    ``source`` is a session (its frames by :func:`teach_app.learning.training_data.session_frames`, with
    ``orientation`` as in :func:`teach_app.learning.training_data.frame_data`) or prepared frame data.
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
    items = frame_items(source, orientation)
    try:
        ks = [check_n_states(n_states)] if n_states is not None else sorted({check_n_states(k) for k in candidates})
        preview = None if n_states is not None or on_preview is None or preview_states is None \
            else check_n_states(preview_states)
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
