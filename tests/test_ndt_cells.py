"""Points -> NDT cells (common.ndt_cells): voxel statistics against numpy, regularisation, the scan path."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import euler_to_matrix, make_transform
from common.ndt_cells import (
    ScanVoxeliser,
    cov6_to_matrix,
    matrix_to_cov6,
    points_to_cells,
    sym3_eig,
    voxel_stats,
    voxel_stats_dense,
)


def _numpy_cells(p: np.ndarray, res: float, min_points: int) -> dict[tuple[int, int, int], tuple]:
    """Obvious reference: group by voxel, mean and sample covariance per voxel."""
    ijk = np.floor(p / res).astype(np.int64)
    keys, inv = np.unique(ijk, axis=0, return_inverse=True)
    out = {}
    for k, key in enumerate(keys):
        q = p[inv.ravel() == k]
        if len(q) >= min_points:
            out[(int(key[0]), int(key[1]), int(key[2]))] = (len(q), q.mean(axis=0), np.cov(q.T))
    return out


def test_voxel_cells_match_numpy_reference_with_transform_and_far_coordinates() -> None:
    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(6000, 3)) * [6, 6, 1.5]).astype(np.float32)
    T = make_transform(euler_to_matrix(0.1, -0.05, 1.2), np.array([1520.3, -873.9, 12.4]))  # campus-far
    cells = points_to_cells(pts, 0.7, min_points=4, eig_ratio=1e-12, eig_floor=1e-15, T=T)
    ref = _numpy_cells(pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3], 0.7, 4)
    assert len(cells) == len(ref) > 100
    for k in range(len(cells)):
        n, mean, cov = ref[tuple(cells.ijk[k])]
        assert cells.counts[k] == n
        np.testing.assert_allclose(cells.means[k], mean, atol=1e-9)
        np.testing.assert_allclose(cov6_to_matrix(cells.covs[k]), cov, atol=1e-9)


def test_dense_voxeliser_equals_hash_voxeliser_and_resets_its_grid() -> None:
    rng = np.random.default_rng(1)
    pts = (rng.normal(size=(20000, 3)) * [15, 15, 2]).astype(np.float32)
    pts[::97] = np.nan
    grid = np.full((80, 80, 30), -1, np.int32)
    off = np.array([-40, -40, -10])
    ijk_d, cnt_d, s_d, ss_d, dropped_d = voxel_stats_dense(pts, grid, 1.0, off, 1.0, 35.0)
    _, ijk_h, cnt_h, s_h, ss_h, dropped_h = voxel_stats(pts, np.eye(3), np.zeros(3), 1.0, 1.0, 35.0)
    assert np.all(grid == -1)
    np.testing.assert_array_equal(ijk_d, ijk_h)  # same first-seen order
    np.testing.assert_array_equal(cnt_d, cnt_h)
    np.testing.assert_allclose(s_d, s_h)
    np.testing.assert_allclose(ss_d, ss_h)
    assert dropped_d == dropped_h == len(pts[::97])
    r = np.linalg.norm(pts, axis=1)
    assert cnt_h.sum() == np.count_nonzero((r >= 1.0) & (r <= 35.0))


def test_hash_table_grows_past_its_initial_capacity() -> None:
    rng = np.random.default_rng(2)
    pts = rng.uniform(-50, 50, size=(30000, 3))
    _, ijk, cnt, _, _, _ = voxel_stats(pts, np.eye(3), np.zeros(3), 0.5, 0.0, np.inf)
    assert len(ijk) > 4096 and cnt.sum() == len(pts)
    assert len(np.unique(ijk, axis=0)) == len(ijk)


def test_jacobi_eigen_and_eigenvalue_clamp() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        A = rng.normal(size=(3, 3))
        A = A @ A.T
        B = A.copy()
        V = np.empty((3, 3))
        sym3_eig(B, V)
        np.testing.assert_allclose(np.sort(np.diag(B)), np.linalg.eigvalsh(A), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(V @ np.diag(np.diag(B)) @ V.T, A, atol=1e-10)
    # a flat patch: the clamp raises the normal's eigenvalue to 0.01 λmax and keeps the plane's shape
    pts = np.c_[rng.uniform(0, 1, 500), rng.uniform(0, 1, 500), np.zeros(500)]
    c = points_to_cells(pts, 1.0, min_points=5, eig_ratio=0.01, eig_floor=1e-6)
    w = np.linalg.eigvalsh(cov6_to_matrix(c.covs[0]))
    assert w[0] == pytest.approx(0.01 * w[2], rel=1e-9)
    assert w[2] == pytest.approx(1 / 12, rel=0.15)
    np.testing.assert_allclose(matrix_to_cov6(cov6_to_matrix(c.covs)), c.covs)


def test_scan_voxeliser_subset_is_deterministic_and_bounded() -> None:
    rng = np.random.default_rng(4)
    pts = (rng.normal(size=(40000, 3)) * [20, 20, 2]).astype(np.float32)
    vox = ScanVoxeliser(1.0, min_points=3, max_range=80.0)
    full = vox.cells(pts)
    a = vox.cells(pts, np.random.default_rng(7), 300)
    b = vox.cells(pts, np.random.default_rng(7), 300)
    assert len(full) > 300 and len(a) == 300 and vox.last_eligible == len(full)
    np.testing.assert_array_equal(a.ijk, b.ijk)
    np.testing.assert_array_equal(a.means, b.means)
    # the subset's cells are exactly the full set's cells with the same voxels
    pos = {tuple(k): i for i, k in enumerate(full.ijk)}
    idx = np.array([pos[tuple(k)] for k in a.ijk])
    np.testing.assert_allclose(a.means, full.means[idx])
    np.testing.assert_allclose(a.covs, full.covs[idx])
    assert np.all(full.counts >= 3)


def test_bad_point_arrays_are_refused() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        points_to_cells(np.zeros((10, 2)), 1.0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        ScanVoxeliser(1.0).cells(np.zeros((10, 4), np.float32))
