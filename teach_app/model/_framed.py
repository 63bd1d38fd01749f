"""Demonstrations seen from every landmark frame, packed once for the TP-HMM's EM, and the
product of Gaussians that fuses frames (:mod:`teach_app.model.tp_hmm`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dtrtri

from teach_app.model._demos import DemoSet, check_demos
from teach_app.model._forward_backward import Batch
from teach_app.model.frames import TaskFrame
from teach_app.model.gaussian import cholesky


#: Demonstrations seen from every frame: ``{frame: [(T_m, D) per demonstration]}`` (frame
#: order is the mapping's), or one such list per frame.
FramedDemos = Mapping[str, Sequence[np.ndarray]] | Sequence[Sequence[np.ndarray]]


@dataclass
class FramedSet:
    """The demonstrations packed once per frame (:class:`DemoSet` each, same lengths)."""

    names: tuple[str, ...]
    sets: list[DemoSet]

    @classmethod
    def pack(cls, demos: FramedDemos, names: Sequence[str] | None = None,
             n_features: int | None = None) -> FramedSet:
        """``demos`` checked: every frame holds the same demonstrations (same count, same
        lengths). With ``names`` (a model's frames) a mapping must have exactly those keys
        and is taken in that order; a plain list must have that many frames."""
        if isinstance(demos, Mapping):
            given = [str(n) for n in demos]
            if names is not None and set(given) != set(names):
                raise ValueError(f"the demonstrations are given in frames {sorted(given)} but the model "
                                 f"has frames {sorted(names)}: pass one list of demonstrations per model frame")
            order = list(names) if names is not None else given
            per_frame = [demos[n] for n in order]
        else:
            per_frame = list(demos)
            if per_frame and isinstance(per_frame[0], np.ndarray) and per_frame[0].ndim == 2:
                raise ValueError("pass the demonstrations per frame: {frame: [(T, D) arrays]} "
                                 "(or one list of arrays per frame), not one list of arrays")
            order = list(names) if names is not None else [str(j) for j in range(len(per_frame))]
            if len(order) != len(per_frame):
                raise ValueError(f"{len(per_frame)} frames of demonstrations given; the model has {len(order)}")
        if not per_frame:
            raise ValueError("no frames given: pass {frame: [(T, D) arrays]} with at least one frame")
        checked = [check_demos(d, n_features) for d in per_frame]
        lengths = [len(d) for d in checked[0]]
        for name, frame in zip(order, checked):
            if [len(d) for d in frame] != lengths:
                raise ValueError(f"frame {name!r} holds demonstrations of lengths {[len(d) for d in frame]}, "
                                 f"frame {order[0]!r} of {lengths}: every frame must see the same demonstrations")
        dims = {frame[0].shape[1] for frame in checked}
        if len(dims) != 1:
            raise ValueError(f"the frames have different dimensions {sorted(dims)}; all must share D")
        return cls(tuple(order), [DemoSet.pack(frame) for frame in checked])

    @property
    def batch(self) -> Batch:
        return self.sets[0].batch

    @property
    def n_samples(self) -> int:
        return self.sets[0].n_samples

    def joint(self) -> np.ndarray:
        """All samples in all frames side by side ``(N, F D)``."""
        return np.hstack([s.x for s in self.sets])


def product_of_gaussians(means: np.ndarray, precisions: np.ndarray, *, what: str = "the fused precision"
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The product of Gaussians given by ``means (..., F, D)`` and precisions ``(..., F, D, D)``
    over the F axis: ``cov = (sum_j Lambda_j)^-1``, ``mean = cov sum_j Lambda_j mu_j``, through
    one Cholesky factor of the summed precision (batched over leading axes)."""
    info = precisions.sum(-3)
    shift = np.einsum("...fde,...fe->...d", precisions, means)
    factor = cholesky(0.5 * (info + np.swapaxes(info, -1, -2)), what=what,
                      advice="a frame covariance is degenerate: refit with a larger `reg`")
    flat = factor.reshape(-1, *factor.shape[-2:])
    inverse = np.stack([dtrtri(c, lower=1)[0] for c in flat]).reshape(factor.shape)  # L^-1, triangular
    cov = np.swapaxes(inverse, -1, -2) @ inverse  # Lambda^-1 = L^-T L^-1
    mean = np.einsum("...de,...e->...d", cov, shift)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def demos_in_frames(world: Sequence[np.ndarray], poses: Sequence[Mapping[str, TaskFrame]],
                    pos_dims: Sequence[int], vel_dims: Sequence[int]) -> dict[str, list[np.ndarray]]:
    """World demonstrations ``(T_m, D)`` seen from every frame, ``{frame: [(T_m, D)]}``, with
    ``poses[m]`` the landmarks' poses during demonstration m (:meth:`TPHMM.fit`'s input)."""
    if len(world) != len(poses):
        raise ValueError(f"{len(world)} demonstrations but {len(poses)} sets of landmark poses: pass one per demonstration")
    if not poses:
        raise ValueError("no demonstrations given")
    names = list(poses[0])
    out: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for demo, pose in zip(world, poses):
        demo = np.asarray(demo, dtype=np.float64)
        if set(pose) != set(names):
            raise ValueError(f"every demonstration needs a pose of the same landmarks {names}, got {sorted(pose)}")
        for name in names:
            transform, offset = pose[name].transform(demo.shape[1], pos_dims, vel_dims)
            out[name].append((demo - offset) @ transform)  # T^T (y - t), row-wise
    return out
