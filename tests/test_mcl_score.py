"""The batched D2D likelihood (services.mcl.ndt_score) against the slow obvious reference."""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from bench.score_floor import gather_floor
from common.geometry import euler_to_matrix
from common.ndt_cells import matrix_to_cov6
from common.ndt_map import NdtLevel
from services.mcl.ndt_score import (
    ScoreMap,
    d2d_constants,
    exp_neg,
    scan_soa,
    score_kernel_parallel,
    score_particles,
    score_reference,
)


def _spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    A = rng.normal(size=(n, 3, 3)) * scale
    return A @ np.swapaxes(A, 1, 2) + 0.01 * scale * np.eye(3)


def random_problem(seed: int, n_particles: int = 40, n_cells: int = 160):  # type: ignore[no-untyped-def]
    """A random map of 1 m cells in a box far from the origin, random scan cells and particle poses."""
    rng = np.random.default_rng(seed)
    corner = np.array([812, -377, -3])
    vox = np.unique(corner + rng.integers(0, [24, 24, 6], size=(2500, 3)), axis=0)
    level = NdtLevel(1.0, vox.astype(np.int32), vox + rng.uniform(0, 1, (len(vox), 3)),
                     matrix_to_cov6(_spd(rng, len(vox), 0.3)), np.full(len(vox), 10, np.int32))
    scan_mu = rng.normal(size=(n_cells, 3)) * [7, 7, 1.5]
    scan_cov = matrix_to_cov6(_spd(rng, n_cells, 0.3))
    R = euler_to_matrix(rng.normal(0, 0.2, n_particles), rng.normal(0, 0.2, n_particles),
                        rng.uniform(-np.pi, np.pi, n_particles))
    t = corner + [12, 12, 3] + rng.normal(size=(n_particles, 3)) * [5, 5, 1]
    t[:3] += 200.0  # a few particles entirely outside the map score 0
    return level, scan_mu, scan_cov, R, t


def unambiguous(level: NdtLevel, scan_mu: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Scan cells whose transformed mean is > 1e-4 m from every voxel face for every particle: the kernel
    finds the voxel in float32, the reference in float64, and only exactly on a face may they differ."""
    m = np.einsum("pij,cj->pci", R, scan_mu) + t[:, None, :]
    f = m / level.resolution - np.floor(m / level.resolution)
    return np.all(np.minimum(f, 1 - f) > 1e-4, axis=(0, 2))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("anneal", [(0.0, 0.0), (0.3, 0.03)])
def test_batched_kernel_equals_slow_reference(seed: int, anneal: tuple[float, float]) -> None:
    level, mu, cov, R, t = random_problem(seed)
    keep = unambiguous(level, mu, R, t)
    assert keep.mean() > 0.5
    mu, cov = mu[keep], cov[keep]
    d1, d2 = d2d_constants(1.0)
    sc = scan_soa(mu, cov, *anneal)
    fast = score_particles(R, t, sc, ScoreMap.from_level(level), d1, d2)
    ref = score_reference(R, t, mu, cov, lambda k: int(level.index.lookup(k[None])[0]), level.means, level.covs,
                          1.0, d1, d2, extra_var=sc[9].astype(np.float64))
    assert np.all(ref[:3] == 0.0) and np.all(fast[:3] == 0.0)
    assert np.count_nonzero(ref > 1.0) > 20  # most particles match many cells
    np.testing.assert_allclose(fast, ref, rtol=2e-5, atol=1e-4)


def test_kernel_is_deterministic_and_parallel_agrees() -> None:
    level, mu, cov, R, t = random_problem(5, n_particles=300)
    d1, d2 = d2d_constants(1.0)
    sm = ScoreMap.from_level(level)
    sc = scan_soa(mu, cov)
    one = score_particles(R, t, sc, sm, d1, d2, threads=1)
    np.testing.assert_array_equal(one, score_particles(R, t, sc, sm, d1, d2, threads=1))
    two = score_particles(R, t, sc, sm, d1, d2, threads=2)
    np.testing.assert_allclose(two, one, rtol=1e-6)
    prev = nb.get_num_threads()
    nb.set_num_threads(1)
    out = np.zeros(len(R))
    try:  # the parallel kernel's numbers do not depend on its thread count
        score_kernel_parallel(R.astype(np.float32), (t - sm.origin).astype(np.float32), sc, sm.grid, sm.dims,
                              sm.offset, np.float32(1.0), sm.mc, d1, d2, out)
    finally:
        nb.set_num_threads(prev)
    np.testing.assert_array_equal(out, two)
    out = np.zeros(len(R))
    R32 = R.astype(np.float32)
    t32 = (t - sm.origin).astype(np.float32)
    gather_floor(R32, t32, sc, sm.grid, sm.dims, sm.offset, np.float32(1.0), sm.mc, out)
    assert np.all(np.isfinite(out))


def test_score_peaks_at_the_true_pose() -> None:
    """Scan cells made by moving map cells into a base frame: the score is largest at that pose."""
    level, _, _, _, _ = random_problem(3)
    rng = np.random.default_rng(9)
    T_R = euler_to_matrix(0.02, -0.01, 0.7)
    T_t = level.means.mean(axis=0)
    pick = rng.choice(len(level), 200, replace=False)
    mu_b = (level.means[pick] - T_t) @ T_R  # R^T (m - t)
    from common.ndt_cells import cov6_to_matrix

    cov_b = matrix_to_cov6(np.einsum("ji,njk,kl->nil", T_R, cov6_to_matrix(level.covs[pick]), T_R))
    d1, d2 = d2d_constants(1.0)
    sc = scan_soa(mu_b, cov_b)
    dx = np.array([[0, 0, 0], [0.3, 0, 0], [0, -0.3, 0], [0, 0, 0.2], [1.0, 1.0, 0]])
    R = np.repeat(T_R[None], len(dx), axis=0)
    s = score_particles(R, T_t + dx, sc, ScoreMap.from_level(level), d1, d2)
    assert np.argmax(s) == 0
    assert s[0] / (-d1 * len(pick)) > 0.9  # nearly every cell matched at the true pose
    s_yaw = score_particles((T_R @ euler_to_matrix(0, 0, 0.05))[None], T_t[None], sc,
                            ScoreMap.from_level(level), d1, d2)
    assert s_yaw[0] < s[0]


def test_d2d_constants_follow_magnusson() -> None:
    d1, d2 = d2d_constants(1.0, 0.55)
    assert d1 == pytest.approx(-2.2167, abs=1e-3) and d2 == pytest.approx(0.4329, abs=1e-3)
    d1b, d2b = d2d_constants(2.0, 0.55)
    assert d1b < 0 and d2b > 0 and (d1b, d2b) != (d1, d2)


@nb.njit
def _exp_all(x):  # type: ignore[no-untyped-def]
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = exp_neg(x[i])
    return out


def test_branch_free_exp_is_accurate() -> None:
    x = -np.linspace(0.0, 30.0, 200001).astype(np.float32)
    got = _exp_all(x).astype(np.float64)
    want = np.exp(x.astype(np.float64))
    assert np.max(np.abs(got - want) / want) < 2e-6
    assert _exp_all(np.array([-80.0], np.float32))[0] < 1e-12
