"""Trajectories, clocks and wheel odometry of the simulated sessions."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import invert_transform, make_transform, matrix_to_euler
from services.sim.config import OdometryConfig, config_for
from services.sim.core import GT_PERIOD_US, build, relative_odometry
from services.sim.odometry import simulate_odometry, true_rates


@pytest.fixture(scope="module")
def longer_tiny() -> tuple:
    """The tiny world with sessions of 250-300 scans (~1 minute): enough to drive and drift."""
    cfg = config_for("tiny", route={"scans_per_session": (250, 300)})
    return cfg, *build(cfg)


def test_ground_truth_100hz_scans_5hz_not_aligned(longer_tiny: tuple) -> None:
    cfg, _world, plans = longer_tiny
    for p in plans.values():
        assert np.all(np.diff(p.gt_utime) == GT_PERIOD_US)
        d = np.diff(p.scan_utime)
        assert np.all(d > 190_000) and np.all(d < 210_000)
        assert abs(d.mean() - 200_000) < 1_000
        assert not np.any(np.isin(p.scan_utime, p.gt_utime))
        assert p.gt_utime[0] < p.scan_utime[0] and p.scan_utime[-1] < p.gt_utime[-1]
        assert p.odom_utime[0] < p.scan_utime[0] and p.scan_utime[-1] < p.odom_utime[-1]
        lo, hi = cfg.route.scans_per_session
        assert lo <= p.n_scans <= hi
        # Sessions are on their own date.
        day = np.datetime64(int(p.gt_utime[0]), "us").astype("datetime64[D]")
        assert str(day) == p.spec.date


def test_motion_is_that_of_a_segway(longer_tiny: tuple) -> None:
    cfg, _world, plans = longer_tiny
    for p in plans.values():
        tr = p.trajectory
        assert tr.speed.max() < 1.35 * cfg.route.cruise_speed_mps
        assert tr.speed[:int(100 * cfg.route.start_pause_s)].max() < 0.05  # standing at the start
        rpy = matrix_to_euler(tr.T_map_base[:, :3, :3])
        pitch, roll = np.degrees(rpy[:, 1]), np.degrees(rpy[:, 0])
        assert 0.1 < pitch.std() < 4.0 and 0.05 < roll.std() < 3.0
        assert np.abs(pitch).max() < 12 and np.abs(roll).max() < 10
        yaw_rate = np.degrees(np.diff(np.unwrap(rpy[:, 2]))) / 0.01
        assert np.abs(yaw_rate).max() < 90  # no heading jumps
        assert tr.distance[-1] > 20.0


def test_trajectories_stay_on_paths(longer_tiny: tuple) -> None:
    cfg, world, plans = longer_tiny
    for p in plans.values():
        xy = p.trajectory.T_map_base[:, :2, 3]
        i, j = world.grid.index(xy)
        # `clear` is the distance beyond a path's edge: the robot stays within its offset of it.
        assert np.max(world.clear[i, j]) < cfg.route.lateral_offset_m + 1.0
        z_ground = world.terrain.height(xy)
        assert np.allclose(p.trajectory.T_map_base[:, 2, 3] - z_ground, cfg.route.body_height_m, atol=1e-6)


def test_odometry_drifts_a_few_percent(longer_tiny: tuple) -> None:
    _cfg, _world, plans = longer_tiny
    rates = []
    for p in plans.values():
        Tg, To = p.T_map_base_scans, p.T_odom_base_scans
        A = Tg[0] @ invert_transform(To[0])  # align the odometry frame at the first scan
        err = np.linalg.norm((A @ To)[:, :3, 3] - Tg[:, :3, 3], axis=1)
        rates.append(err[-1] / p.distance_m)
        assert err.max() / p.distance_m < 0.12
    rates = np.array(rates)
    assert np.all(rates > 1e-4), "odometry must drift"
    assert 0.002 < np.median(rates) < 0.05


def test_odometry_drift_statistics_on_a_long_drive() -> None:
    # 1 km straight at 1.4 m/s with gentle S-bends; 12 seeds: a few percent, never zero.
    t = np.arange(0.0, 1000.0 / 1.4, 0.01)
    s = 1.4 * t
    yaw = 0.3 * np.sin(s / 40.0)
    xy = np.c_[np.cumsum(np.cos(yaw)) * 0.014, np.cumsum(np.sin(yaw)) * 0.014]
    R = np.zeros((len(t), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw), 1
    T = make_transform(R, np.c_[xy, np.zeros(len(t))])
    v, _w = true_rates(t, T)
    assert np.allclose(v, 1.4, atol=1e-3)
    drift = []
    for seed in range(12):
        odo = simulate_odometry(t, T, OdometryConfig(), np.random.default_rng(seed))
        A = T[0] @ invert_transform(odo.T_odom_base[0])
        drift.append(np.linalg.norm((A @ odo.T_odom_base[-1])[:3, 3] - T[-1, :3, 3]) / 1000.0)
        # The covariance grows with distance.
        assert np.all(np.diff(odo.cov[:, 0, 0]) >= 0) and odo.cov[-1, 5, 5] > odo.cov[0, 5, 5]
    drift = np.array(drift)
    assert drift.min() > 1e-3 and 0.004 < np.median(drift) < 0.05 and drift.max() < 0.12


def test_relative_odometry_composes_back() -> None:
    rng = np.random.default_rng(1)
    yaw = np.cumsum(rng.normal(0, 0.1, 20))
    R = np.zeros((20, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw), 1
    T = make_transform(R, np.cumsum(rng.normal(0, 1, (20, 3)), axis=0))
    rel = relative_odometry(T)
    acc = np.eye(4)
    for k in range(20):
        acc = acc @ rel[k]
        assert np.allclose(acc, T[k], atol=1e-9)
