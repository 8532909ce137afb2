"""Odometry motion model (services.mcl.motion) and particle sources (services.mcl.seeding)."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import euler_to_matrix, invert_transform, make_transform, matrix_to_euler, wrap_angle
from services.mcl.config import MotionConfig
from services.mcl.motion import motion_noise_std, propagate, relative_motion
from services.mcl.seeding import PosePrior, sample_seed, uniform_particles, uniform_positions


def _poses(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    R = euler_to_matrix(rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), rng.uniform(-3, 3, n))
    return R, rng.normal(size=(n, 3)) * 20


def test_propagation_without_noise_composes_the_odometry_motion() -> None:
    rng = np.random.default_rng(0)
    T_prev = make_transform(euler_to_matrix(0.01, -0.02, 0.4), np.array([5.0, 1.0, 0.2]))
    T_cur = make_transform(euler_to_matrix(0.015, -0.01, 0.55), np.array([5.6, 1.4, 0.21]))
    u = relative_motion(T_prev, T_cur)
    np.testing.assert_allclose(T_prev @ u, T_cur, atol=1e-12)
    R, t = _poses(50, rng)
    R2, t2 = propagate(R, t, u, np.zeros(6), rng)
    want = make_transform(R, t) @ u
    np.testing.assert_allclose(R2, want[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(t2, want[:, :3, 3], atol=1e-12)


def test_noise_scales_with_motion_and_matches_its_std() -> None:
    cfg = MotionConfig()
    still = motion_noise_std(np.eye(4), cfg)
    np.testing.assert_allclose(still, [cfg.floor_xy, cfg.floor_xy, cfg.floor_z, cfg.floor_tilt, cfg.floor_tilt,
                                       cfg.floor_yaw])
    u = make_transform(euler_to_matrix(0, 0, 0.2), np.array([1.0, 0.0, 0.0]))
    std = motion_noise_std(u, cfg)
    assert std[0] == pytest.approx(cfg.floor_xy + cfg.trans_per_m + 0.2 * cfg.trans_per_rad)
    assert std[5] == pytest.approx(cfg.floor_yaw + 0.2 * cfg.rot_per_rad + cfg.rot_per_m)
    np.testing.assert_allclose(motion_noise_std(u, cfg, gain=3.0), 3 * std)
    # the sampled body-frame deviations have that std
    rng = np.random.default_rng(1)
    n = 40000
    R0 = np.repeat(np.eye(3)[None], n, axis=0)
    R, t = propagate(R0, np.zeros((n, 3)), u, std, rng)
    dev = invert_transform(u)[None] @ make_transform(R, t)  # N(δ) = u⁻¹ T'
    rpy = matrix_to_euler(dev[:, :3, :3])
    np.testing.assert_allclose(dev[:, :3, 3].std(axis=0), std[:3], rtol=0.03)
    np.testing.assert_allclose(rpy.std(axis=0), std[3:], rtol=0.03)
    assert np.all(np.abs(dev[:, :3, 3].mean(axis=0)) < 4 * std[:3] / np.sqrt(n))


def test_seed_sampling_matches_the_covariances() -> None:
    rng = np.random.default_rng(2)
    T = make_transform(euler_to_matrix(0.0, 0.0, 2.5), np.array([100.0, -50.0, 3.0]))
    pc = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 0.5]])
    oc = np.diag([0.0225, 0.0225, 0.25])
    seed = PosePrior.from_pose(T, pc, oc, 123)
    R, t = sample_seed(seed, 60000, rng)
    np.testing.assert_allclose(np.cov(t.T), pc, atol=0.06)
    np.testing.assert_allclose(t.mean(axis=0), T[:3, 3], atol=0.03)
    rpy = matrix_to_euler(np.einsum("ji,njk->nik", T[:3, :3], R))  # body-frame deviation
    np.testing.assert_allclose(np.var(rpy, axis=0), np.diag(oc), rtol=0.04)
    # fixed mode: the given covariance replaces the seed's
    _, t2 = sample_seed(seed, 60000, rng, position_cov=np.diag([70.0, 70.0, 3.0]))
    np.testing.assert_allclose(np.var(t2, axis=0), [70.0, 70.0, 3.0], rtol=0.03)
    with pytest.raises(ValueError, match="position"):
        PosePrior(np.zeros(2), np.eye(3), np.array([0, 0, 0, 1.0]), np.eye(3), 0)
    with pytest.raises(ValueError, match="position_cov"):
        PosePrior(np.zeros(3), np.full((3, 3), np.nan), np.array([0, 0, 0, 1.0]), np.eye(3), 0)


def test_uniform_baseline_grid_voxel_filter_and_yaws() -> None:
    one = uniform_positions(np.array([[10.1, 20.1, 0.1]]))
    assert len(one) == 27  # 3 × 3 × 3 at 0.2 m: one point per 0.2 m voxel
    np.testing.assert_allclose(one.mean(axis=0), [10.1, 20.1, 0.1], atol=1e-9)
    assert np.allclose(np.unique(np.round(one[:, 0] - 10.1, 6)), [-0.2, 0.0, 0.2])
    # a second explored position 5 cm away shares the voxels: merged to their centroids
    two = uniform_positions(np.array([[10.1, 20.1, 0.1], [10.13, 20.12, 0.1]]))
    assert 27 <= len(two) < 54
    R, t = uniform_particles(np.array([[0.1, 0.1, 0.1]]), n_yaws=8)
    assert len(t) == 27 * 8
    yaws = np.sort(np.unique(np.round(wrap_angle(matrix_to_euler(R)[:, 2]), 9)))
    np.testing.assert_allclose(np.diff(yaws), np.pi / 4, atol=1e-9)
    np.testing.assert_allclose(matrix_to_euler(R)[:, :2], 0.0, atol=1e-12)
