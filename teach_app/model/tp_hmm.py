"""A task-parameterized HMM: one chain of states seen from every landmark frame at once.

Calinon's task-parameterized model (Calinon 2016, "A tutorial on task-parameterized movement
learning and retrieval"; pbdlib's TP-GMM / TP-HMM): every demonstration m is expressed in
each of the F landmark frames, ``x^(j) = R_j^T (x - o_j)`` with that demonstration's poses.
The K states are shared by all frames, and state k has one Gaussian ``N(mu_kj, Sigma_kj)``
in every frame j. The emission density of a sample is the product over frames,

    b_k(x_t) = prod_j N(x_t^(j); mu_kj, Sigma_kj),

so the E-step is the plain forward-backward with the frames' log-densities summed, and the
M-step gives every frame its own weighted moments under the *same* responsibilities. A state
is narrow in the frames in which the demonstrations agree there (the plate while scooping,
the mouth at the end) and wide in the others.

For new landmark poses, each state's frame Gaussians are carried to the world and multiplied
(:meth:`TPHMM.fuse`): precisions add, so the frame that is sure of a state decides where it
lies. The result is a plain :class:`HMM` in the world, reproduced like any other
(docs/method.md section 4).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2

from teach_app.model._demos import floor_variances, kbins_labels, variances
from teach_app.model._forward_backward import Posteriors, forward, forward_backward
from teach_app.model._framed import FramedDemos, FramedSet, demos_in_frames, product_of_gaussians
from teach_app.model.frames import TaskFrame
from teach_app.model.gaussian import log_density_prec, precision_cholesky
from teach_app.model.hmm import HMM, _distinct_at_least, chain_update, check_params, initial_chain, run_em

#: Default ``reg`` of a TP-HMM, chosen by measurement (``teach-app bench landmarks``): lower
#: than the HMM's 1e-3, because a frame's variance includes how much the landmarks moved, so
#: the same fraction of it would blur the frame that the demonstrations agree in as much as
#: the others (and with few demonstrations a frame that agrees by chance then competes).
REG = 1e-4


#: :meth:`TPHMM.fused` reports a fused goal further than this many spreads of the surest
#: frame's goal from that goal: the frames pull the end apart.
GOAL_CONFLICT = 4.0


@dataclass(frozen=True)
class Fused:
    """A TP-HMM fused for one layout: ``world`` (an :class:`HMM` in the world), ``goal``
    (``(mean (D,), cov (D, D))`` where the demonstrations end, or None), ``goal_position``
    (its position part ``(P,)``) and ``note`` (a sentence when the frames disagree about the
    goal, else None)."""

    world: HMM
    goal: tuple[np.ndarray, np.ndarray] | None = None
    goal_position: np.ndarray | None = None
    note: str | None = None


class TPHMM:
    """Task-parameterized HMM with ``n_states`` states, each a full-covariance Gaussian in
    every landmark frame.

    Parameters: as :class:`HMM` (``reg * diag(var)`` of each frame's data is added to that
    frame's covariances at every M-step, default :data:`REG`; ``init="kbins"`` cuts the
    demonstrations, seen from all frames at once, in equal time segments per motion
    alternative).

    Learned attributes: ``frame_names`` (F,) in the order of the frame axis, ``priors (K,)``,
    ``trans (K, K)``, ``means (K, F, D)``, ``covs (K, F, D, D)``, ``finals (K,)``,
    ``goal_means (F, D)`` and ``goal_covs (F, D, D)`` (where the demonstrations end, seen from
    each frame: the mean and covariance of their last samples, with the same regularisation),
    ``log_likelihoods_``, ``n_iter_``, ``converged_``.
    """

    def __init__(self, n_states: int, *, max_iter: int = 100, tol: float = 1e-5, reg: float = REG,
                 init: str = "kbins", left_to_right: bool = False, random_state: int = 0) -> None:
        self.n_states = n_states
        self.max_iter = max_iter
        self.tol = tol
        self.reg = reg
        self.init = init
        self.left_to_right = left_to_right
        self.random_state = random_state

    def _check_hyper_parameters(self) -> None:
        """The constructor's arguments, checked as the HMM checks its own."""
        HMM(self.n_states, max_iter=self.max_iter, tol=self.tol, reg=self.reg, init=self.init,
            left_to_right=self.left_to_right, random_state=self.random_state)._check_hyper_parameters()

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_params(cls, priors: np.ndarray, trans: np.ndarray, means: np.ndarray, covs: np.ndarray, *,
                    frame_names: Sequence[str], finals: np.ndarray | None = None,
                    goal_means: np.ndarray | None = None, goal_covs: np.ndarray | None = None,
                    **hmm_kwargs) -> TPHMM:
        """A TP-HMM with the given parameters: ``priors (K,)``, ``trans (K, K)``, ``means
        (K, F, D)``, ``covs (K, F, D, D)``, ``frame_names`` (F,), optionally ``finals (K,)``
        and the goal ``goal_means (F, D)``, ``goal_covs (F, D, D)`` (both or neither); every
        frame checked by :func:`~teach_app.model.hmm.check_params`."""
        shape = np.shape(means)
        if len(shape) != 3:
            raise ValueError(f"means has shape {shape}; expected (K, F, D): per state, one row per frame")
        k, f, d = shape
        names = tuple(str(n) for n in frame_names)
        if len(names) != f or len(set(names)) != f:
            raise ValueError(f"frame_names {list(names)} must name the F = {f} frames of `means`, each once")
        if np.shape(covs) != (k, f, d, d):
            raise ValueError(f"covs has shape {np.shape(covs)}; expected {(k, f, d, d)} for the K={k} states, "
                             f"F={f} frames and D={d} dimensions of means")
        checked = [check_params(priors, trans, np.asarray(means)[:, j], np.asarray(covs)[:, j], finals,
                                label=lambda n, name=name: f"{n} in frame {name!r}" if n in ("means", "covs") else n)
                   for j, name in enumerate(names)]
        model = cls(k, **hmm_kwargs)
        model._check_hyper_parameters()
        model.frame_names = names
        model.priors, model.trans, _, _, model.finals = checked[0]
        model.means = np.stack([c[2] for c in checked], 1)
        model.covs = np.stack([c[3] for c in checked], 1)
        model.goal_means = model.goal_covs = None
        if (goal_means is None) != (goal_covs is None):
            raise ValueError("pass goal_means and goal_covs together (or neither)")
        if goal_means is not None:  # checked as F "states" of D dimensions
            _, _, model.goal_means, model.goal_covs, _ = check_params(
                np.full(f, 1.0 / f), np.full((f, f), 1.0 / f), goal_means, goal_covs,
                label=lambda n: {"means": "goal_means", "covs": "goal_covs"}.get(n, n))
            if model.goal_means.shape != (f, d):
                raise ValueError(f"goal_means has shape {model.goal_means.shape}; expected {(f, d)}")
        return model

    @property
    def n_frames(self) -> int:
        return self.means.shape[1]

    @property
    def n_features(self) -> int:
        """D, the dimensions of a sample in one frame."""
        return self.means.shape[2]

    @property
    def n_parameters(self) -> int:
        """Free parameters: K-1 priors, K(K-1) transitions, per state and frame D means and
        D(D+1)/2 covariances."""
        k, f, d = self.n_states, self.n_frames, self.n_features
        return (k - 1) + k * (k - 1) + k * f * (d + d * (d + 1) // 2)

    def frame_model(self, name: str) -> HMM:
        """The states as seen from frame ``name`` alone: an :class:`HMM` in that frame's
        coordinates (the shared priors and transitions; e.g. to draw each frame's ellipsoids
        at its landmark)."""
        j = self._frame_index(name)
        return HMM.from_params(self.priors, self.trans, self.means[:, j], self.covs[:, j], finals=self.finals)

    def _frame_index(self, name: str) -> int:
        self._check_fitted()
        if name not in self.frame_names:
            raise ValueError(f"the model has no frame {name!r}; its frames are {list(self.frame_names)}")
        return self.frame_names.index(name)

    def _check_fitted(self) -> None:
        if not hasattr(self, "means"):
            raise ValueError("the model has no parameters yet: fit it first or build it with TPHMM.from_params")

    # -- the E-step -----------------------------------------------------------------------
    def _pack(self, demos: FramedDemos) -> FramedSet:
        self._check_fitted()
        return FramedSet.pack(demos, self.frame_names, self.n_features)

    def _emissions(self, data: FramedSet) -> np.ndarray:
        """``log b (N, K)``: the frames' log-densities summed (the product of densities)."""
        k, f, d = self.means.shape
        prec, log_det = precision_cholesky(self.covs.reshape(k * f, d, d))
        prec, log_det = prec.reshape(k, f, d, d), log_det.reshape(k, f)
        log_b = data.sets[0].log_density(self.means[:, 0], prec[:, 0], log_det[:, 0])
        for j in range(1, f):
            log_b = log_b + data.sets[j].log_density(self.means[:, j], prec[:, j], log_det[:, j])
        return log_b

    def _expect(self, data: FramedSet) -> Posteriors:
        return forward_backward(self._emissions(data), self.priors, self.trans, data.batch)

    def score(self, demos: FramedDemos) -> float:
        """Total log-likelihood of the demonstrations seen from all frames."""
        data = self._pack(demos)
        return float(forward(self._emissions(data), self.priors, self.trans, data.batch)[1].sum())

    def posteriors(self, demos: FramedDemos) -> list[np.ndarray]:
        """State posteriors ``gamma`` of every demonstration, a list of ``(T_m, K)``."""
        data = self._pack(demos)
        return data.sets[0].split(np.ascontiguousarray(self._expect(data).gamma))

    def bic(self, demos: FramedDemos) -> float:
        """``-2 log L + n_params log N`` with N the number of samples (of one frame)."""
        data = self._pack(demos)
        log_lik = forward(self._emissions(data), self.priors, self.trans, data.batch)[1].sum()
        return float(-2.0 * log_lik + self.n_parameters * np.log(data.n_samples))

    # -- learning -------------------------------------------------------------------------
    def em_step(self, demos: FramedDemos) -> float:
        """One EM iteration in place; returns the log-likelihood *before* it."""
        data = self._pack(demos)
        return self._em_step(data, self._reg_diag(data))

    def _reg_diag(self, data: FramedSet) -> np.ndarray:
        """``(F, D)``: what every M-step adds to the diagonal of each frame's covariances."""
        return self.reg * np.stack([floor_variances(s.var) for s in data.sets])

    def _em_step(self, data: FramedSet, reg_diag: np.ndarray) -> float:
        post = self._expect(data)
        k, f, d = self.n_states, len(data.sets), data.sets[0].x.shape[1]
        means, covs = np.empty((k, f, d)), np.empty((k, f, d, d))
        for j, frame in enumerate(data.sets):  # the same responsibilities in every frame
            weight, means[:, j], covs[:, j] = frame.moments(post.gamma)
        if self.reg:
            covs.reshape(k, f, d * d)[:, :, ::d + 1] += reg_diag
        least = 1e-10 * data.n_samples
        if weight.min() < least:
            means, covs = self._reseed(data, means, covs, weight < least, reg_diag)
        self.priors, self.trans, self.finals = chain_update(post, self.trans)
        self.means, self.covs = means, covs
        return float(post.log_likelihood.sum())

    def _reseed(self, data: FramedSet, means: np.ndarray, covs: np.ndarray, empty: np.ndarray,
                reg_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # An empty state moves to the samples the model explains worst (over all frames), with
        # each frame's spread of the data.
        full = ~empty
        total = sum(log_density_prec(s.x, means[full, j], *precision_cholesky(covs[full, j]))
                    for j, s in enumerate(data.sets))
        worst = np.argsort(total.max(1))
        for j, s in enumerate(data.sets):
            spread = np.atleast_2d(np.cov(s.x.T)) + np.diag(reg_diag[j] + 1e-12 * variances(s.x))
            for rank, i in enumerate(np.flatnonzero(empty)):
                means[i, j] = s.x[worst[rank % len(worst)]]
                covs[i, j] = spread / self.n_states
        return means, covs

    def fit(self, demos: FramedDemos, *, callback: Callable[[int, float], None] | None = None) -> TPHMM:
        """Initialise (unless ``init="params"``), then run EM until the per-sample
        log-likelihood gain is below ``tol`` or ``max_iter`` iterations are done.

        ``demos``: ``{frame: [(T_m, D) per demonstration]}``, the same demonstrations in every
        frame. ``callback(iteration, log_likelihood)`` is called after every iteration.
        """
        self._check_hyper_parameters()
        if self.init == "params":
            if not hasattr(self, "means"):
                raise ValueError('init="params" continues from given parameters: build the model with '
                                 "TPHMM.from_params(...) or fit it once first")
            data = self._pack(demos)
        else:
            data = FramedSet.pack(demos)
        distinct = _distinct_at_least(data.joint(), self.n_states)
        if self.n_states > distinct:
            raise ValueError(f"n_states={self.n_states} exceeds the {distinct} distinct samples of the "
                             "demonstrations: use fewer states or more demonstrations")
        reg_diag = self._reg_diag(data)
        if self.init != "params":
            self.frame_names = data.names
            self._initialise(data, reg_diag)
        run_em(self, data, reg_diag, callback, "EM")
        self.goal_means, self.goal_covs = _goal(data, reg_diag)
        return self

    def _initialise(self, data: FramedSet, reg_diag: np.ndarray) -> None:
        k, f = self.n_states, len(data.sets)
        joint = data.joint()
        if self.init == "kbins":
            labels = kbins_labels(data.sets[0].split(joint), k)
        else:
            scale = np.sqrt(np.concatenate([floor_variances(s.var) for s in data.sets]))
            _, labels = kmeans2(joint / scale, k, minit="++", seed=self.random_state)
        d = data.sets[0].x.shape[1]
        means, covs = np.empty((k, f, d)), np.empty((k, f, d, d))
        for j, s in enumerate(data.sets):
            floor = np.maximum(reg_diag[j], 1e-3 * floor_variances(s.var))  # keeps a rank-deficient segment usable
            for i in range(k):
                members = s.x[labels == i]
                if len(members) == 0:
                    members = s.x
                means[i, j] = members.mean(0)
                centred = members - means[i, j]
                covs[i, j] = centred.T @ centred / len(members) + np.diag(floor)
        self.means, self.covs = means, covs
        self.priors, self.trans = initial_chain(labels, data.batch.starts, data.batch.ends, k, self.left_to_right)

    # -- reproduction -----------------------------------------------------------------------
    def fuse(self, frames: Mapping[str, TaskFrame], pos_dims: Sequence[int], vel_dims: Sequence[int]) -> HMM:
        """The world HMM for landmarks at ``frames`` (``{name: TaskFrame}``, one per model frame).

        Each state's frame Gaussians are carried to the world (positions ``R mu + o``,
        velocities ``R mu``, covariances ``R Sigma R^T`` block-wise) and multiplied: the
        precisions ``Lambda = sum_j Lambda_j`` add, the mean is ``Lambda^-1 sum_j Lambda_j mu_j``.
        Through Cholesky factors only: ``Lambda_j = U_j U_j^T`` of the frame covariances,
        rotated (the transforms are orthogonal), then one factor of ``Lambda`` per state.
        Priors, transitions and finals are the model's.
        """
        means, precisions = self._in_world(self.means, self.covs, frames, pos_dims, vel_dims)
        mean, cov = product_of_gaussians(means, precisions)
        return HMM.from_params(self.priors, self.trans, mean, cov, finals=self.finals)

    def fused(self, frames: Mapping[str, TaskFrame], pos_dims: Sequence[int], vel_dims: Sequence[int]) -> Fused:
        """Everything a reproduction for landmarks at ``frames`` needs, computed once: the world
        HMM (:meth:`fuse`; its ``ends`` the fused goal in the states where demonstrations end),
        the fused goal, and a sentence when the frames disagree about it (:meth:`goal_conflict`
        beyond :data:`GOAL_CONFLICT` spreads)."""
        if frames is None:
            raise ValueError("a TPHMM needs the landmarks' poses: pass frames={name: TaskFrame} for its "
                             f"frames {list(self.frame_names)}")
        world = self.fuse(frames, pos_dims, vel_dims)
        if self.goal_means is None:
            return Fused(world)
        mean, cov, _, _ = self.fuse_goal(frames, pos_dims, vel_dims)
        ends = world.means.copy()
        ends[np.asarray(self.finals) > 0] = mean
        world.ends = ends
        name, distance, spreads = self.goal_conflict(frames, pos_dims, vel_dims)
        note = None
        if spreads > GOAL_CONFLICT:
            note = (f"the landmarks' frames disagree about where the motion ends: it ends {100 * distance:.1f} cm "
                    f"from where frame {name!r} puts the goal ({spreads:.1f} times the spread of the "
                    "demonstrations there); the layout is unlike the demonstrated ones")
        return Fused(world, (mean, cov), mean[list(pos_dims)], note)

    def fuse_goal(self, frames: Mapping[str, TaskFrame], pos_dims: Sequence[int], vel_dims: Sequence[int]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where the demonstrations end, for landmarks at ``frames``: the frames' goal Gaussians
        carried to the world and multiplied, ``(mean (D,), cov (D, D))``, and each frame's own
        goal in the world, means ``(F, D)`` and precisions ``(F, D, D)`` (where that frame
        alone would end, and how sure it is)."""
        if self.goal_means is None:
            raise ValueError("the model has no goal: fit it, or pass goal_means and goal_covs to from_params")
        means, precisions = self._in_world(self.goal_means[None], self.goal_covs[None], frames, pos_dims, vel_dims)
        mean, cov = product_of_gaussians(means, precisions, what="the fused goal precision")
        return mean[0], cov[0], means[0], precisions[0]

    def goal_conflict(self, frames: Mapping[str, TaskFrame], pos_dims: Sequence[int], vel_dims: Sequence[int]
                      ) -> tuple[str, float, float]:
        """How far the fused goal lies from the goal of the frame surest of it (the largest
        position precision, e.g. the end landmark's): ``(frame name, distance, Mahalanobis
        distance in that frame's goal spread)``. Far (several spreads) means the landmarks are
        placed in a way the demonstrations never showed, and the frames pull the end apart."""
        mean, _, means, precisions = self.fuse_goal(frames, pos_dims, vel_dims)
        pos = list(pos_dims)
        block = precisions[:, pos][:, :, pos]
        sure = int(np.argmax(np.linalg.slogdet(block)[1]))
        delta = mean[pos] - means[sure, pos]
        return self.frame_names[sure], float(np.linalg.norm(delta)), float(np.sqrt(delta @ block[sure] @ delta))

    def _in_world(self, means: np.ndarray, covs: np.ndarray, frames: Mapping[str, TaskFrame],
                  pos_dims: Sequence[int], vel_dims: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Frame Gaussians ``means (K, F, D)``, ``covs (K, F, D, D)`` in the world: means and
        precisions (``T Lambda T^T``: the transforms are orthogonal)."""
        self._check_fitted()
        missing = set(self.frame_names) - set(frames)
        if missing:
            raise ValueError(f"no pose given for frame(s) {sorted(missing)}: pass frames={{name: TaskFrame}} "
                             f"for every model frame {list(self.frame_names)}")
        k, f, d = means.shape
        prec, _ = precision_cholesky(covs.reshape(k * f, d, d))
        prec = prec.reshape(k, f, d, d)
        world_means, world_prec = np.empty_like(means), np.empty((k, f, d, d))
        for j, name in enumerate(self.frame_names):
            transform, offset = frames[name].transform(d, pos_dims, vel_dims)
            u = transform @ prec[:, j]  # world precision factor: (T U)(T U)^T = T Lambda T^T
            world_prec[:, j] = u @ np.swapaxes(u, 1, 2)
            world_means[:, j] = means[:, j] @ transform.T + offset
        return world_means, world_prec


def _goal(data: FramedSet, reg_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(F, D)`` means and ``(F, D, D)`` covariances of the demonstrations' last samples in
    every frame, plus ``reg_diag`` (floored at 1e-6 of each frame's variance: a handful of
    demonstrations never spans all D dimensions)."""
    last = np.stack([s.x[s.batch.ends] for s in data.sets])  # (F, M, D)
    mean = last.mean(1)
    centred = last - mean[:, None]
    cov = np.einsum("fmd,fme->fde", centred, centred) / last.shape[1]
    floor = np.stack([1e-6 * floor_variances(s.var) for s in data.sets])
    d = cov.shape[-1]
    cov.reshape(len(cov), d * d)[:, ::d + 1] += np.maximum(reg_diag, floor)
    return mean, cov


__all__ = ["Fused", "TPHMM", "demos_in_frames"]
