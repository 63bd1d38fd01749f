"""Quaternion and pose helpers shared by every layer (numpy only, vectorised).

Conventions used throughout teach_app:

- a quaternion is ``(w, x, y, z)``, unit norm, Hamilton product;
- a pose is a ``(7,)`` array ``(x, y, z, qw, qx, qy, qz)``: position in metres, then the
  unit quaternion of the orientation; ``(..., 7)`` arrays are batches of poses;
- a transform is a ``(4, 4)`` homogeneous matrix (``(..., 4, 4)`` for batches).

Every function accepts leading batch dimensions and broadcasts them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> np.ndarray:
    """Hamilton product ``q1 * q2`` of ``(..., 4)`` quaternions (w, x, y, z)."""
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)


def quat_conjugate(q: ArrayLike) -> np.ndarray:
    """Conjugate ``(w, -x, -y, -z)`` of ``(..., 4)`` quaternions (the inverse of a unit one)."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def quat_normalise(q: ArrayLike) -> np.ndarray:
    """``(..., 4)`` quaternions scaled to unit norm; raises ``ValueError`` on a zero quaternion."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("cannot normalise a zero quaternion")
    return q / norm


def quat_rotate(q: ArrayLike, v: ArrayLike) -> np.ndarray:
    """Rotate ``(..., 3)`` vectors ``v`` by unit quaternions ``q (..., 4)``."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    # v' = v + 2 w (u x v) + 2 u x (u x v): no matrix per sample.
    uv = np.cross(u, v)
    return v + 2.0 * (w * uv + np.cross(u, uv))


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)``."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def matrix_to_quat(r: ArrayLike) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` with ``w >= 0`` of rotation matrices ``(..., 3, 3)``.

    Uses the numerically safe branch (largest diagonal term) for every sample.
    """
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    candidates = np.stack([
        np.stack([1 + m00 + m11 + m22, r[..., 2, 1] - r[..., 1, 2],
                  r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], axis=-1),
        np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22,
                  r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], axis=-1),
        np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0],
                  1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], axis=-1),
        np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                  r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], axis=-1),
    ], axis=-2)  # (..., 4 branches, 4)
    branch = np.argmax(np.stack([m00 + m11 + m22, m00, m11, m22], axis=-1), axis=-1)
    q = np.take_along_axis(candidates, branch[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def pose_to_matrix(pose: ArrayLike) -> np.ndarray:
    """``(..., 4, 4)`` transforms of ``(..., 7)`` poses."""
    pose = np.asarray(pose, dtype=float)
    out = np.zeros(pose.shape[:-1] + (4, 4))
    out[..., :3, :3] = quat_to_matrix(pose[..., 3:])
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose(m: ArrayLike) -> np.ndarray:
    """``(..., 7)`` poses (quaternion with ``w >= 0``) of ``(..., 4, 4)`` transforms."""
    m = np.asarray(m, dtype=float)
    return np.concatenate([m[..., :3, 3], matrix_to_quat(m[..., :3, :3])], axis=-1)


def pose_inverse(pose: ArrayLike) -> np.ndarray:
    """Inverse of ``(..., 7)`` poses: ``pose_multiply(pose_inverse(a), a)`` is the identity."""
    pose = np.asarray(pose, dtype=float)
    qi = quat_conjugate(pose[..., 3:])
    return np.concatenate([-quat_rotate(qi, pose[..., :3]), qi], axis=-1)


def pose_multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Composition ``a * b`` of ``(..., 7)`` poses (``b`` expressed in ``a``'s frame)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return np.concatenate([a[..., :3] + quat_rotate(a[..., 3:], b[..., :3]),
                           quat_multiply(a[..., 3:], b[..., 3:])], axis=-1)


def pose_relative(frame: ArrayLike, pose: ArrayLike) -> np.ndarray:
    """``pose`` (world, ``(..., 7)``) expressed in the frame whose world pose is ``frame``."""
    return pose_multiply(pose_inverse(frame), pose)


def quat_continuous(q: ArrayLike, axis: int = -2) -> np.ndarray:
    """Flip signs along a time ``axis`` so consecutive quaternions lie in one hemisphere.

    ``q`` is ``(..., T, 4)`` (time on ``axis``, default the second to last); the first sample
    is put in the ``w >= 0`` hemisphere and each next one takes the sign of the closest
    representative (``q`` and ``-q`` are the same rotation), so the components vary smoothly
    as a learning model expects.
    """
    q = np.moveaxis(np.array(q, dtype=float), axis, -2)
    if q.shape[-2] == 0:
        return np.moveaxis(q, -2, axis)
    dots = np.sum(q[..., 1:, :] * q[..., :-1, :], axis=-1)
    first = np.where(q[..., :1, 0] < 0, -1.0, 1.0)
    # The sign of sample k is the product of the flips of every step up to k.
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=-1)
    signs = np.concatenate([first, first * flips], axis=-1)
    return np.moveaxis(q * signs[..., None], -2, axis)
