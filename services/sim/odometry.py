"""Wheel odometry like NCLT's `odometry_mu_100hz`: integrated wheel speed and gyro yaw rate.

The true body speed and yaw rate along the trajectory are corrupted as a real Segway's are:
speed by a per-session scale error (wheel radius, tyre pressure) and white noise proportional to
speed (encoders read zero when standing); yaw rate by a scale error, a per-session bias that
random-walks, and white noise (the gyro integrates its bias even when standing). Roll and
pitch come from the IMU's gravity reference: small noise, no drift. Integrating gives a pose
in the odometry frame (origin and heading zero at the first sample) that drifts by a few per
cent of the distance driven; the covariance grows with distance and time accordingly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, make_transform, matrix_to_euler, wrap_angle
from services.sim.config import OdometryConfig

F64 = NDArray[np.float64]


@dataclass
class Odometry:
    """T_odom_base (M, 4, 4) REP-103 and cov (M, 6, 6) over x, y, z, roll, pitch, yaw at the given
    sample times."""

    T_odom_base: F64
    cov: F64


def true_rates(t_s: F64, T_map_base: F64) -> tuple[F64, F64]:
    """Per interval (M-1,): forward body speed (m/s, signed) and yaw rate (rad/s) of the truth."""
    dt = np.diff(t_s)
    dp = np.diff(T_map_base[:, :3, 3], axis=0)
    fwd = T_map_base[:-1, :3, 0]
    v = np.sum(dp * fwd, axis=1) / dt
    yaw = matrix_to_euler(T_map_base[:, :3, :3])[:, 2]
    w = wrap_angle(np.diff(yaw)) / dt
    return v, w


def simulate_odometry(t_s: F64, T_map_base: F64, cfg: OdometryConfig, rng: np.random.Generator) -> Odometry:
    """Integrate noisy wheel speed and yaw rate over the samples t_s (M,) of a true trajectory."""
    M = len(t_s)
    dt = np.diff(t_s)
    v, w = true_rates(t_s, T_map_base)
    n = M - 1
    scale_v = 1.0 + rng.normal(0.0, cfg.speed_scale_sigma)
    scale_w = 1.0 + rng.normal(0.0, cfg.yaw_rate_scale_sigma)
    bias0 = rng.normal(0.0, cfg.yaw_rate_bias_sigma)
    bias = bias0 + np.cumsum(rng.normal(0.0, 1.0, n) * cfg.yaw_rate_bias_walk * np.sqrt(dt))
    v_m = v * scale_v + cfg.speed_noise * np.abs(v) * rng.normal(0.0, 1.0, n)
    w_m = w * scale_w + bias + rng.normal(0.0, 1.0, n) * cfg.yaw_rate_noise / np.sqrt(dt)
    rpy_true = matrix_to_euler(T_map_base[:, :3, :3])
    # IMU tilt: slowly varying error, not white (it is a filtered estimate).
    tilt = np.deg2rad(cfg.tilt_noise_deg)
    k = min(50, M)
    err = np.stack([np.convolve(rng.normal(0.0, 1.0, M + k), np.ones(k) / np.sqrt(k), "valid")[:M]
                    for _ in range(2)], axis=1) * tilt
    roll = rpy_true[:, 0] + err[:, 0]
    pitch = rpy_true[:, 1] + err[:, 1]
    yaw = np.r_[0.0, np.cumsum(w_m * dt)]
    R = euler_to_matrix(roll, pitch, yaw)
    # Midpoint rule: each interval advances along the mean of its two forward axes.
    fwd = R[:, :, 0]
    step = 0.5 * (fwd[:-1] + fwd[1:]) * (v_m * dt)[:, None]
    p = np.r_[np.zeros((1, 3)), np.cumsum(step, axis=0)]
    T = make_transform(R, p)
    # Covariance: distance-proportional translation, time- and turn-proportional heading.
    ds = np.abs(v_m) * dt
    dist = np.r_[0.0, np.cumsum(ds)]
    el = t_s - t_s[0]
    var_h = np.r_[0.0, np.cumsum(cfg.yaw_rate_noise**2 * dt + (cfg.yaw_rate_scale_sigma * w * dt) ** 2)]
    var_h += (cfg.yaw_rate_bias_sigma * el) ** 2 + cfg.yaw_rate_bias_walk**2 * el**3 / 3.0
    var_long = (cfg.speed_scale_sigma * dist) ** 2 + np.r_[0.0, np.cumsum((cfg.speed_noise * ds) ** 2)]
    var_lat = var_long + var_h * dist**2 / 3.0
    cov = np.zeros((M, 6, 6))
    cov[:, 0, 0] = var_long + var_lat * 0.5 + 1e-6
    cov[:, 1, 1] = var_long + var_lat * 0.5 + 1e-6
    cov[:, 2, 2] = (0.01 * dist) ** 2 + 1e-6
    cov[:, 3, 3] = cov[:, 4, 4] = tilt**2 + 1e-8
    cov[:, 5, 5] = var_h + 1e-8
    return Odometry(T_odom_base=T, cov=cov)
