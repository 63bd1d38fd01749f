"""Task frames (landmarks): data in a landmark's frame, and models carried back to the world.

A landmark n with pose (o_n, R_n) sees a world position x as ``R_n^T (x - o_n)`` and a
velocity dx as ``R_n^T dx``. One HMM is learned per frame; for a reproduction with new
landmark poses, each frame's model is mapped to the world with the *new* pose, where the
frames' regressions are fused by a product of Gaussians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from teach_app.model.gaussian import affine
from teach_app.model.hmm import HMM


@dataclass(frozen=True)
class TaskFrame:
    """A landmark's pose: ``origin (P,)`` and ``rotation (P, P)`` (columns = frame axes in the
    world, a proper rotation). P is the number of position dimensions of the model."""

    origin: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        rotation = np.asarray(self.rotation, dtype=np.float64)
        p = len(origin)
        if rotation.shape != (p, p):
            raise ValueError(f"rotation must be ({p}, {p}) to match an origin of {p} coordinates, "
                             f"got {rotation.shape}")
        if not np.all(np.isfinite(origin)) or not np.all(np.isfinite(rotation)):
            raise ValueError("task frame contains NaN or inf")
        if not np.allclose(rotation.T @ rotation, np.eye(p), atol=1e-6) or np.linalg.det(rotation) < 0:
            raise ValueError("rotation must be a proper rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "rotation", rotation)

    @classmethod
    def identity(cls, n_dims: int) -> TaskFrame:
        return cls(np.zeros(n_dims), np.eye(n_dims))

    def to_local(self, positions: np.ndarray, velocities: np.ndarray | None = None
                 ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """World ``positions (..., P)`` (and ``velocities``) expressed in this frame."""
        local = (np.asarray(positions) - self.origin) @ self.rotation
        if velocities is None:
            return local
        return local, np.asarray(velocities) @ self.rotation

    def to_world(self, positions: np.ndarray) -> np.ndarray:
        """Positions ``(..., P)`` given in this frame, in the world."""
        return np.asarray(positions) @ self.rotation.T + self.origin

    def transform(self, n_dims: int, pos_dims: Sequence[int], vel_dims: Sequence[int]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """``(T (D, D), t (D,))`` with ``y_world = T y_frame + t`` for a model's ``n_dims``
        dimensions: positions ``R y + o``, velocities ``R y``, other dimensions unchanged.
        ``T`` is orthogonal (a rotation per block)."""
        transform = np.eye(n_dims)
        offset = np.zeros(n_dims)
        pos, vel = list(pos_dims), list(vel_dims)
        if len(pos) != len(self.origin) or len(vel) != len(self.origin):
            raise ValueError(f"the frame has {len(self.origin)} coordinates but the model has "
                             f"{len(pos)} position and {len(vel)} velocity dimensions")
        transform[np.ix_(pos, pos)] = self.rotation
        transform[np.ix_(vel, vel)] = self.rotation
        offset[pos] = self.origin
        return transform, offset

    def model_to_world(self, model: HMM, pos_dims: Sequence[int], vel_dims: Sequence[int]) -> HMM:
        """The HMM learned in this frame, with its states carried to the world by this pose.

        Positions map to ``R mu + o``, velocities to ``R mu``; covariances to ``R Sigma R^T``
        (block-wise). Other dimensions are unchanged. Priors and transitions are shared.
        """
        transform, offset = self.transform(model.means.shape[1], pos_dims, vel_dims)
        means, covs = affine(model.means, model.covs, transform, offset)
        ends = getattr(model, "ends", None)
        world = HMM.from_params(model.priors, model.trans, means, 0.5 * (covs + np.swapaxes(covs, 1, 2)),
                                finals=getattr(model, "finals", None),
                                ends=None if ends is None else ends @ transform.T + offset)
        return world
