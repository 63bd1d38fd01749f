"""Fidelity metrics against references and shapes with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.model.metrics import (direction_error, dtw_distance, final_error, resample, rmse,
                                     swept_error_area, velocity_rmse)


def dtw_reference(a: np.ndarray, b: np.ndarray) -> float:
    """The textbook O(n m) recursion, one cell at a time."""
    n, m = len(a), len(b)
    d = np.full((n + 1, m + 1), np.inf)
    d[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost = float(np.linalg.norm(a[i - 1] - b[j - 1]))
            d[i, j] = cost + min(d[i - 1, j - 1], d[i - 1, j], d[i, j - 1])
    return float(d[n, m])


@pytest.mark.parametrize("seed", range(6))
def test_dtw_matches_the_reference(seed):
    rng = np.random.default_rng(seed)
    n, m, p = rng.integers(1, 25, size=2).tolist() + [int(rng.integers(1, 4))]
    a = np.cumsum(rng.normal(size=(n, p)), axis=0)
    b = np.cumsum(rng.normal(size=(m, p)), axis=0)
    assert dtw_distance(a, b) == pytest.approx(dtw_reference(a, b), rel=1e-12, abs=1e-12)
    assert dtw_distance(b, a) == pytest.approx(dtw_reference(a, b), rel=1e-12, abs=1e-12)


def test_dtw_is_batched_over_leading_axes():
    rng = np.random.default_rng(7)
    a = np.cumsum(rng.normal(size=(2, 3, 17, 2)), axis=2)
    b = np.cumsum(rng.normal(size=(2, 3, 11, 2)), axis=2)
    out = dtw_distance(a, b)
    assert out.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            assert out[i, j] == pytest.approx(dtw_reference(a[i, j], b[i, j]), rel=1e-12)
    with pytest.raises(ValueError, match="same leading shape"):
        dtw_distance(a, b[:1])


def test_dtw_known_values():
    line = np.linspace(0, 1, 50)[:, None] * np.array([[3.0, 4.0]])
    assert dtw_distance(line, line) == 0.0
    # A time-warped copy (same samples, some repeated: a pause) costs nothing.
    warped = line[np.r_[0, 0, 0, 1:20, 20, 20, 20:50]]
    assert dtw_distance(line, warped) == pytest.approx(0.0, abs=1e-12)
    shifted = line + 2.0 * np.array([-0.8, 0.6])          # 2 away along the normal
    # Each matched pair is at least 2 apart and the path has at least 50 pairs.
    assert dtw_distance(line, shifted) == pytest.approx(2.0 * 50)    # the diagonal is optimal
    assert dtw_distance(np.zeros((1, 2)), np.array([[3.0, 4.0], [0.0, 0.0]])) == pytest.approx(5.0)


def test_dtw_rejects_mismatched_dimensions():
    with pytest.raises(ValueError, match="same P"):
        dtw_distance(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        dtw_distance(np.full((5, 2), np.nan), np.zeros((5, 2)))


def test_resample_keeps_both_ends_and_is_linear():
    traj = np.stack([np.arange(11.0), np.arange(11.0) ** 2], axis=1)
    out = resample(traj, 21)
    assert out.shape == (21, 2)
    np.testing.assert_array_equal(out[0], traj[0])
    np.testing.assert_array_equal(out[-1], traj[-1])
    np.testing.assert_allclose(out[:, 0], np.linspace(0, 10, 21))
    np.testing.assert_allclose(out[1, 1], 0.5 * (0 + 1))                 # midway between 0 and 1
    np.testing.assert_allclose(resample(traj, 11), traj)
    batch = resample(np.stack([traj, 2 * traj]), 6)
    assert batch.shape == (2, 6, 2)
    np.testing.assert_allclose(batch[1], 2 * batch[0])
    with pytest.raises(ValueError, match="at least 2"):
        resample(traj, 1)


def test_rmse_final_and_velocity_errors():
    a = np.zeros((4, 2))
    b = np.array([[3.0, 4.0]] * 2 + [[0.0, 0.0]] * 2)
    assert rmse(a, b) == pytest.approx(np.sqrt(25 * 2 / 4))
    assert velocity_rmse(b, b) == 0.0
    np.testing.assert_allclose(rmse(np.stack([a, a]), np.stack([a, b])), [0.0, np.sqrt(12.5)])
    assert final_error(b, [0.0, 1.0]) == pytest.approx(1.0)
    np.testing.assert_allclose(final_error(np.stack([a, b + 1]), np.zeros(2)), [0.0, np.sqrt(2)])
    with pytest.raises(ValueError, match="resample"):
        rmse(np.zeros((4, 2)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="coordinates"):
        final_error(a, np.zeros(3))


def test_direction_error():
    v = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 1.0], [0.0, 0.0]])
    assert direction_error(v, 3 * v) == pytest.approx(0.0, abs=1e-15)
    assert direction_error(v, -v) == pytest.approx(2.0)
    rotated = v @ np.array([[0.0, 1.0], [-1.0, 0.0]])                   # 90 degrees
    assert direction_error(v, rotated) == pytest.approx(1.0)
    half = np.array([[1.0, 0.0], [1.0, 0.0]])
    assert direction_error(half, np.array([[1.0, 0.0], [1.0, 1.0]])) == pytest.approx(
        0.5 * (1 - np.cos(np.pi / 4)))
    with pytest.raises(ValueError, match="zero velocity"):
        direction_error(np.zeros((3, 2)), v[:3])


def test_swept_area_of_parallel_lines_and_identity():
    x = np.linspace(0, 5, 30)
    a = np.stack([x, np.zeros_like(x)], axis=1)
    b = a + np.array([0.0, 2.0])
    assert swept_error_area(a, b) == pytest.approx(10.0)
    assert swept_error_area(b, a) == pytest.approx(10.0)
    assert swept_error_area(a, a) == 0.0
    # b sampled 3x more densely: resampled to the same number of points, same area.
    dense = np.stack([np.linspace(0, 5, 90), np.full(90, 2.0)], axis=1)
    assert swept_error_area(a, dense) == pytest.approx(10.0)


def test_swept_area_of_concentric_arcs_is_exact():
    n = 40
    theta = np.linspace(0, np.pi, n)
    ring = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    r1, r2 = 1.0, 3.0
    # Inscribed polygons: each quadrilateral is (r2^2 - r1^2) sin(dtheta) / 2.
    expected = 0.5 * (r2 ** 2 - r1 ** 2) * (n - 1) * np.sin(np.pi / (n - 1))
    assert swept_error_area(r1 * ring, r2 * ring) == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(0.5 * np.pi * (r2 ** 2 - r1 ** 2), rel=2e-3)


def test_swept_area_of_crossing_paths_counts_both_lobes():
    # An X: the shoelace of the bow-tie would give 0; the swept area is two triangles of 1/4.
    a = np.array([[0.0, 0.0], [1.0, 1.0]])
    b = np.array([[0.0, 1.0], [1.0, 0.0]])
    assert swept_error_area(a, b) == pytest.approx(0.5)
    # Rungs crossing (b traversed backwards): lobes (0,0)-(1,0)-(.5,.5) and (.5,.5)-(0,1)-(1,1).
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([[1.0, 1.0], [0.0, 1.0]])
    assert swept_error_area(a, b) == pytest.approx(0.5)


def test_swept_area_is_2d_only():
    with pytest.raises(ValueError, match="2-D"):
        swept_error_area(np.zeros((5, 3)), np.zeros((5, 3)))
