"""A continuous HMM with full-covariance Gaussian states, learned by Baum-Welch.

Demonstrations are a sequence of ``(T_m, D)`` arrays of different lengths; they are never
concatenated without their boundaries.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.cluster.vq import kmeans2

from teach_app.model._demos import DemoSet, floor_variances, kbins_labels, variances
from teach_app.model._forward_backward import Posteriors, forward, forward_backward
from teach_app.model.gaussian import cholesky, log_density_prec, precision_cholesky

#: Probability added to every transition and prior at initialisation: a hard zero stays zero
#: under Baum-Welch, and then a second chain (a motion alternative) could never be learned.
TRANS_FLOOR = 1e-3
#: How far from one given priors and transition rows may sum (numpy.isclose's default).
_SUM_TOL = 1e-5 + 1e-8
#: How far from symmetric given covariances may be, relative to their largest entry.
_SYMMETRY_TOL = 1e-9
#: The ways :meth:`HMM.fit` can start.
INITS = ("kbins", "kmeans", "params")


class HMM:
    """Hidden Markov Model with ``n_states`` full-covariance Gaussian states.

    Parameters
    ----------
    n_states : number of states K.
    max_iter : maximum number of Baum-Welch iterations.
    tol : stop when the log-likelihood gain *per sample* falls below this (unit-free).
    reg : ``reg * diag(var(data))`` is added to every covariance at every M-step; 0 allows none.
    init : "kbins" (demonstrations are grouped by shape, one group per motion alternative; each
        group gets its own chain of states and every demonstration is cut in equal time
        segments along it), "kmeans", or "params" (continue from the current parameters, e.g.
        those of :meth:`from_params`).
    left_to_right : keep hard zeros below the diagonal and beyond the next state
        (no motion alternatives then); the default starts left-to-right but ergodic.
    random_state : seed for k-means and for re-seeding empty states.

    The constructor only stores these (scikit-learn's convention); :meth:`fit` and
    :meth:`from_params` check them.

    Learned attributes (set by :meth:`fit`, or given to :meth:`from_params`): ``priors (K,)``,
    ``trans (K, K)`` (rows sum to one), ``means (K, D)``, ``covs (K, D, D)``, ``finals (K,)``
    (where the demonstrations end, averaged over them), ``ends (K, D)`` (per state, the mean of
    the demonstrations' last samples weighted by how likely each ended there, the state's mean
    where none did: a reproduction's goal; None when not known). :meth:`fit` also sets
    ``log_likelihoods_`` (one per iteration), ``n_iter_`` and ``converged_``.
    """

    def __init__(self, n_states: int, *, max_iter: int = 100, tol: float = 1e-5, reg: float = 1e-3,
                 init: str = "kbins", left_to_right: bool = False, random_state: int = 0) -> None:
        self.n_states = n_states
        self.max_iter = max_iter
        self.tol = tol
        self.reg = reg
        self.init = init
        self.left_to_right = left_to_right
        self.random_state = random_state

    def _check_hyper_parameters(self) -> None:
        """The constructor's arguments; a ``ValueError`` says which one to change."""
        if not _is_count(self.n_states):
            raise ValueError(f"n_states must be at least 1 (an integer), got {self.n_states!r}")
        if not _is_count(self.max_iter):
            raise ValueError(f"max_iter must be at least 1 (an integer), got {self.max_iter!r}")
        if not isinstance(self.tol, numbers.Real):
            raise ValueError(f"tol must be a number (a log-likelihood gain per sample), got {self.tol!r}")
        if not isinstance(self.reg, numbers.Real) or not self.reg >= 0:
            raise ValueError(f"reg must be >= 0, got {self.reg!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be 'kbins', 'kmeans' or 'params', got {self.init!r}")

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_params(cls, priors: np.ndarray, trans: np.ndarray, means: np.ndarray, covs: np.ndarray,
                    *, finals: np.ndarray | None = None, ends: np.ndarray | None = None, **hmm_kwargs) -> HMM:
        """An HMM with the given parameters (``priors (K,)``, ``trans (K, K)``, ``means (K, D)``,
        ``covs (K, D, D)``, optionally ``finals (K,)`` and ``ends (K, D)``; checked by
        :func:`check_params`), ready
        to score, reproduce, or refine with :meth:`em_step`."""
        priors, trans, means, covs, finals = check_params(priors, trans, means, covs, finals)
        model = cls(len(means), **hmm_kwargs)
        model._check_hyper_parameters()
        model.priors, model.trans, model.means, model.covs, model.finals = priors, trans, means, covs, finals
        model.ends = None if ends is None else checked_ends(ends, means.shape)
        return model

    @property
    def n_features(self) -> int:
        return self.means.shape[1]

    @property
    def n_parameters(self) -> int:
        """Free parameters: K-1 priors, K(K-1) transitions, K D means, K D(D+1)/2 covariances."""
        k, d = self.n_states, self.n_features
        return (k - 1) + k * (k - 1) + k * d + k * d * (d + 1) // 2

    # -- the E-step -----------------------------------------------------------------------
    def _pack(self, demos: Sequence[np.ndarray]) -> DemoSet:
        """The demonstrations checked against the model's parameters (which it must have)."""
        if not hasattr(self, "means"):
            raise ValueError("the model has no parameters yet: fit it first or build it with HMM.from_params")
        return DemoSet.pack(demos, self.means.shape[1])

    def _emissions(self, data: DemoSet) -> np.ndarray:
        return data.log_density(self.means, *precision_cholesky(self.covs))

    def _expect(self, data: DemoSet) -> Posteriors:
        return forward_backward(self._emissions(data), self.priors, self.trans, data.batch)

    def score(self, demos: Sequence[np.ndarray]) -> float:
        """Total log-likelihood of the demonstrations."""
        data = self._pack(demos)
        return float(forward(self._emissions(data), self.priors, self.trans, data.batch)[1].sum())

    def posteriors(self, demos: Sequence[np.ndarray]) -> list[np.ndarray]:
        """State posteriors ``gamma`` of every demonstration, a list of ``(T_m, K)``."""
        data = self._pack(demos)
        return data.split(np.ascontiguousarray(self._expect(data).gamma))

    def bic(self, demos: Sequence[np.ndarray]) -> float:
        """``-2 log L + n_params log N`` with N the number of samples."""
        data = self._pack(demos)
        log_lik = forward(self._emissions(data), self.priors, self.trans, data.batch)[1].sum()
        return float(-2.0 * log_lik + self.n_parameters * np.log(data.n_samples))

    # -- learning -------------------------------------------------------------------------
    def em_step(self, demos: Sequence[np.ndarray]) -> float:
        """One Baum-Welch iteration in place; returns the log-likelihood *before* it."""
        data = self._pack(demos)
        return self._em_step(data, self.reg * floor_variances(data.var))

    def _em_step(self, data: DemoSet, reg_diag: np.ndarray) -> float:
        post = self._expect(data)
        weight, means, covs = data.moments(post.gamma)
        # The moments are symmetric by construction; only the diagonal gets the regularisation.
        if self.reg:
            d = covs.shape[-1]
            covs.reshape(len(covs), d * d)[:, ::d + 1] += reg_diag
        least = 1e-10 * data.n_samples
        if weight.min() < least:
            means, covs = self._reseed(data.x, means, covs, weight < least, reg_diag)
        self.priors, self.trans, self.finals = chain_update(post, self.trans)
        self.ends = _ends(post.last, data.x[data.batch.ends], means)
        self.means, self.covs = means, covs
        return float(post.log_likelihood.sum())

    def _reseed(self, x: np.ndarray, means: np.ndarray, covs: np.ndarray, empty: np.ndarray,
                reg_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # An empty state moves to the samples the model explains worst, with the data's spread.
        full = ~empty
        worst = np.argsort(log_density_prec(x, means[full], *precision_cholesky(covs[full])).max(1))
        spread = np.atleast_2d(np.cov(x.T)) + np.diag(reg_diag + 1e-12 * variances(x))
        for rank, k in enumerate(np.flatnonzero(empty)):
            means[k] = x[worst[rank % len(worst)]]
            covs[k] = spread / self.n_states
        return means, covs

    def fit(self, demos: Sequence[np.ndarray], *, callback: Callable[[int, float], None] | None = None) -> HMM:
        """Initialise (unless ``init="params"``), then run Baum-Welch until the per-sample
        log-likelihood gain is below ``tol`` or ``max_iter`` iterations are done.

        ``callback(iteration, log_likelihood)`` is called after every iteration (progress bars).
        """
        self._check_hyper_parameters()
        if self.init == "params" and not hasattr(self, "means"):
            raise ValueError('init="params" continues from given parameters: build the model with '
                             "HMM.from_params(...) or fit it once first")
        data = self._pack(demos) if self.init == "params" else DemoSet.pack(demos)
        distinct = _distinct_at_least(data.x, self.n_states)
        if self.n_states > distinct:
            raise ValueError(f"n_states={self.n_states} exceeds the {distinct} distinct samples of the "
                             "demonstrations: use fewer states or more demonstrations")
        reg_diag = self.reg * floor_variances(data.var)
        if self.init != "params":
            self._initialise(data, reg_diag)
        run_em(self, data, reg_diag, callback, "Baum-Welch")
        return self

    def _initialise(self, data: DemoSet, reg_diag: np.ndarray) -> None:
        k, x = self.n_states, data.x
        var = floor_variances(data.var)
        if self.init == "kbins":
            labels = kbins_labels(data.split(x), k)
        else:
            _, labels = kmeans2(x / np.sqrt(var), k, minit="++", seed=self.random_state)
        floor = 1e-3 * var  # init only: keeps a rank-deficient segment usable
        d = x.shape[1]
        means, covs = np.empty((k, d)), np.empty((k, d, d))
        for i in range(k):
            members = x[labels == i]
            if len(members) == 0:
                members = x
            means[i] = members.mean(0)
            centred = members - means[i]
            covs[i] = centred.T @ centred / len(members) + np.diag(np.maximum(reg_diag, floor))
        self.means, self.covs = means, covs
        self.priors, self.trans = initial_chain(labels, data.batch.starts, data.batch.ends, k, self.left_to_right)


def chain_update(post: Posteriors, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Baum-Welch's priors ``(K,)``, transitions ``(K, K)`` and finals ``(K,)`` (where the
    sequences end) from the E-step ``post``; ``trans`` is the current matrix, whose row stays
    for a state never left (or never reached)."""
    rows = post.xi_sum @ np.ones(len(trans))
    if rows.min() > 0:
        trans = post.xi_sum / rows[:, None]
    else:
        trans = np.where(rows[:, None] > 0, post.xi_sum / np.where(rows > 0, rows, 1.0)[:, None], trans)
    first, last = np.ones(len(post.first)) @ post.first, np.ones(len(post.last)) @ post.last
    return first / first.sum(), trans, last / last.sum()


def initial_chain(labels: np.ndarray, starts: np.ndarray, last: np.ndarray, k: int, left_to_right: bool
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Priors and transitions of ``k`` states counted from the state ``labels (N,)`` of
    sequences that start at rows ``starts (M,)`` and end at rows ``last (M,)``, floored by
    :data:`TRANS_FLOOR` (``left_to_right``: hard zeros off the diagonal and the next state)."""
    ends = np.zeros(len(labels), dtype=bool)
    ends[last] = True
    counts = np.zeros((k, k))
    np.add.at(counts, (labels[:-1][~ends[:-1]], labels[1:][~ends[:-1]]), 1.0)
    first = np.bincount(labels[starts], minlength=k).astype(float)
    if left_to_right:
        allowed = np.eye(k) + np.eye(k, k=1)
        counts = (counts + TRANS_FLOOR) * allowed
        first = np.eye(k)[0]
    else:
        counts += TRANS_FLOOR * np.maximum(counts.sum(1, keepdims=True), 1.0)
        first = first + TRANS_FLOOR * first.sum()
    return first / first.sum(), counts / counts.sum(1, keepdims=True)


def check_params(priors: np.ndarray, trans: np.ndarray, means: np.ndarray, covs: np.ndarray,
                 finals: np.ndarray | None = None, *, label: Callable[[str], str] = str
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Given HMM parameters as float64 copies, checked: ``priors (K,)`` and every row of
    ``trans (K, K)`` non-negative and summing to one, ``means (K, D)``, ``covs (K, D, D)``
    symmetric positive definite, optional ``finals (K,)``; real and finite. The one check of
    parameters that were not fitted here (:meth:`HMM.from_params`, a session's stored models);
    its ``ValueError`` names the argument as ``label(name)`` (e.g. "model 'ball' 'covs'")."""
    means = np.atleast_2d(_real("means", means, label))
    if means.ndim != 2:
        raise ValueError(f"{label('means')} has shape {means.shape}; expected (K, D): one row per state")
    k, d = means.shape

    def shaped(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        array = _real(name, value, label)
        if array.shape != shape:
            raise ValueError(f"{label(name)} has shape {array.shape}; expected {shape} for the K={k} states "
                             f"and D={d} dimensions of {label('means')}")
        return array

    priors, trans, covs = shaped("priors", priors, (k,)), shaped("trans", trans, (k, k)), shaped("covs", covs, (k, d, d))
    finals = None if finals is None else shaped("finals", finals, (k,))
    for name, array in (("priors", priors), ("trans", trans), ("means", means), ("covs", covs), ("finals", finals)):
        if array is not None and not np.all(np.isfinite(array)):
            raise ValueError(f"{label(name)} contains NaN or inf")
    if priors.min() < 0 or abs(priors.sum() - 1.0) > _SUM_TOL:
        raise ValueError(f"{label('priors')} must be non-negative and sum to 1")
    if trans.min() < 0 or np.abs(trans.sum(1) - 1.0).max() > _SUM_TOL:
        raise ValueError(f"{label('trans')} must be non-negative and sum to 1 per row")
    if np.abs(covs - np.swapaxes(covs, 1, 2)).max() > _SYMMETRY_TOL * np.abs(covs).max():
        raise ValueError(f"{label('covs')} are not symmetric")
    cholesky(covs, what=f"the given covariance ({label('covs')})",  # raises if not positive definite
             advice="pass symmetric positive-definite (D, D) matrices, e.g. add a small multiple of the identity")
    return priors, trans, means, covs, finals


def _ends(last: np.ndarray, x_last: np.ndarray, means: np.ndarray) -> np.ndarray:
    """``(K, D)``: per state the mean of the sequences' last samples ``x_last (M, D)`` weighted by
    ``last (M, K)`` (gamma at them); ``means`` for a state no sequence ends in."""
    weight = last.sum(0)
    ended = weight > 1e-12
    ends = means.copy()
    ends[ended] = (last.T @ x_last)[ended] / weight[ended, None]
    return ends


def checked_ends(ends: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Given ``ends`` as a float64 ``(K, D)`` copy, real and finite (else a ``ValueError``)."""
    array = _real("ends", ends, str)
    if array.shape != shape:
        raise ValueError(f"ends has shape {array.shape}; expected {shape} for the K={shape[0]} states "
                         f"and D={shape[1]} dimensions of means")
    if not np.all(np.isfinite(array)):
        raise ValueError("ends contains NaN or inf")
    return array


def _real(name: str, value: np.ndarray, label: Callable[[str], str]) -> np.ndarray:
    """``value`` as a float64 copy; a ``ValueError`` names it unless it holds real numbers."""
    array = np.asarray(value)
    if array.dtype.kind not in "fiu":
        raise ValueError(f"{label(name)} must hold real numbers, not dtype {array.dtype}")
    return np.array(array, dtype=np.float64)


def _is_count(value: object) -> bool:
    """Whether ``value`` is an integer >= 1 (a number of states or iterations)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= 1


def _distinct_at_least(x: np.ndarray, wanted: int) -> int:
    """The number of distinct rows of ``x``, or a lower bound of it that is at least ``wanted``.

    Equal rows project to equal values, so the distinct values of one projection never
    outnumber the distinct rows; they usually settle the question at a fraction of the cost
    of sorting whole rows.
    """
    projected = x @ np.linspace(1.0, 2.0, x.shape[1])
    bound = len(np.unique(projected))
    return bound if bound >= wanted else len(np.unique(x, axis=0))


def run_em(model: Any, data: Any, reg_diag: np.ndarray, callback: Callable[[int, float], None] | None,
           name: str) -> None:
    """EM iterations of ``model`` (an HMM or a TP-HMM: ``_em_step``, ``max_iter``, ``tol``) on
    ``data`` until the gain in log-likelihood per sample is below ``tol``; sets
    ``log_likelihoods_``, ``n_iter_`` and ``converged_``. A ``ValueError`` (named ``name``) when
    the parameters diverged to non-finite values."""
    model.log_likelihoods_, model.converged_ = [], False
    for model.n_iter_ in range(1, model.max_iter + 1):
        ll = model._em_step(data, reg_diag)
        model.log_likelihoods_.append(ll)
        if callback is not None:
            callback(model.n_iter_, ll)
        if len(model.log_likelihoods_) > 1 and (ll - model.log_likelihoods_[-2]) / data.n_samples < model.tol:
            model.converged_ = True
            break
    if not all(np.all(np.isfinite(getattr(model, a))) for a in ("priors", "trans", "means", "covs")):
        raise ValueError(f"{name} diverged to non-finite parameters: increase `reg` or use fewer states")
