"""teach_app.poses: quaternion and pose helpers against scipy's Rotation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from teach_app.poses import (
    matrix_to_pose, matrix_to_quat, pose_inverse, pose_multiply, pose_relative, pose_to_matrix,
    quat_conjugate, quat_continuous, quat_multiply, quat_normalise, quat_rotate, quat_to_matrix,
)

RNG = np.random.default_rng(5)


def _random_quats(n: int) -> np.ndarray:
    return quat_normalise(RNG.normal(size=(n, 4)))


def _scipy(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])  # scipy is (x, y, z, w)


def test_multiply_conjugate_rotate_match_scipy():
    a, b = _random_quats(50), _random_quats(50)
    ab = quat_multiply(a, b)
    np.testing.assert_allclose(quat_to_matrix(ab), (_scipy(a) * _scipy(b)).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_multiply(a, quat_conjugate(a)), np.tile([1.0, 0, 0, 0], (50, 1)), atol=1e-12)
    v = RNG.normal(size=(50, 3))
    np.testing.assert_allclose(quat_rotate(a, v), _scipy(a).apply(v), atol=1e-12)


def test_matrix_round_trips_including_near_180_degrees():
    q = _random_quats(200)
    q[:4] = [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1e-9, 0.6, 0.8, 0]]  # every branch
    q = quat_normalise(q)
    back = matrix_to_quat(quat_to_matrix(q))
    assert (back[:, 0] >= 0).all()
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)  # same rotation
    pose = np.concatenate([RNG.normal(size=(200, 3)), q], axis=1)
    m = pose_to_matrix(pose)
    assert m.shape == (200, 4, 4)
    np.testing.assert_allclose(pose_to_matrix(matrix_to_pose(m)), m, atol=1e-12)


def test_pose_algebra_matches_matrices():
    a = np.concatenate([RNG.normal(size=(20, 3)), _random_quats(20)], axis=1)
    b = np.concatenate([RNG.normal(size=(20, 3)), _random_quats(20)], axis=1)
    np.testing.assert_allclose(pose_to_matrix(pose_multiply(a, b)), pose_to_matrix(a) @ pose_to_matrix(b), atol=1e-12)
    np.testing.assert_allclose(pose_to_matrix(pose_inverse(a)), np.linalg.inv(pose_to_matrix(a)), atol=1e-12)
    rel = pose_relative(a[0], b)  # one frame, a batch of poses (broadcast)
    np.testing.assert_allclose(pose_to_matrix(rel), np.linalg.inv(pose_to_matrix(a[0])) @ pose_to_matrix(b), atol=1e-12)


def test_hemisphere_continuity():
    q = _random_quats(1)[0]
    steps = quat_normalise(q + 0.01 * RNG.normal(size=(100, 4)))
    flipped = steps * np.where(RNG.random(100) < 0.5, -1.0, 1.0)[:, None]
    smooth = quat_continuous(flipped)
    assert smooth[0, 0] >= 0
    assert (np.sum(smooth[1:] * smooth[:-1], axis=1) > 0).all()
    np.testing.assert_allclose(np.abs(smooth), np.abs(flipped))  # only signs change
    batch = quat_continuous(np.stack([flipped, -flipped]))  # (2, T, 4): time on axis -2
    np.testing.assert_allclose(batch[0], batch[1])
    with pytest.raises(ValueError, match="zero quaternion"):
        quat_normalise([0.0, 0.0, 0.0, 0.0])
