"""Odometry motion model of the particles (DESIGN §7 mcl).

The control u between two scans is the relative odometry motion u = T_odom_base(prev)⁻¹ · T_odom_base(cur)
(a pose in the previous base_link frame; odometry drift over one step is small, its absolute frame
irrelevant). Every particle moves by u and then by its own noise, applied in its new body frame:

    T' = T · u · N(δ),   δ = (x, y, z, roll, pitch, yaw) ~ N(0, diag(σ²)),   N(δ) = (Rz Ry Rx(δ_rpy), δ_xyz)

with standard deviations proportional to the motion (MotionConfig):
    σ_x = σ_y = floor_xy + trans_per_m·|Δt| + trans_per_rad·|Δθ|
    σ_z       = floor_z + z_per_m·|Δt|
    σ_roll = σ_pitch = floor_tilt + tilt_per_m·|Δt|
    σ_yaw     = floor_yaw + rot_per_rad·|Δθ| + rot_per_m·|Δt|
where |Δt| is the translation and |Δθ| the rotation angle of u. The floors keep a converged set from
collapsing onto copies of one particle (resampling duplicates particles; the floor makes them differ
again), and all σ are multiplied by `gain` (MotionConfig.unlocalised_gain while the filter is not
localised, 1 once it is) so a converging set explores around partial matches.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, invert_transform, rotation_angle
from services.mcl.config import MotionConfig

F64 = NDArray[np.float64]


def relative_motion(T_odom_prev: F64, T_odom_cur: F64) -> F64:
    """u = T_odom_prev⁻¹ · T_odom_cur (4, 4): the motion in the previous base_link frame."""
    return invert_transform(np.asarray(T_odom_prev, float)) @ np.asarray(T_odom_cur, float)


def motion_noise_std(u: F64, cfg: MotionConfig, gain: float = 1.0) -> F64:
    """(6,) standard deviations of x, y, z (m), roll, pitch, yaw (rad) for motion u (see module docstring)."""
    dt = float(np.linalg.norm(u[:3, 3]))
    dth = float(rotation_angle(np.eye(3), u[:3, :3]))
    sxy = cfg.floor_xy + cfg.trans_per_m * dt + cfg.trans_per_rad * dth
    sz = cfg.floor_z + cfg.z_per_m * dt
    stilt = cfg.floor_tilt + cfg.tilt_per_m * dt
    syaw = cfg.floor_yaw + cfg.rot_per_rad * dth + cfg.rot_per_m * dt
    return gain * np.array([sxy, sxy, sz, stilt, stilt, syaw])


def propagate(R: F64, t: F64, u: F64, std: F64, rng: np.random.Generator) -> tuple[F64, F64]:
    """Move particles (R (N, 3, 3), t (N, 3)) by u (4, 4) and per-particle noise of `std` (6,).

    Returns new (R, t) arrays: R' = R · u_R · R(δ_rpy), t' = t + R · (u_t + u_R · δ_xyz)."""
    n = len(R)
    d = rng.standard_normal((n, 6)) * np.asarray(std, float)
    Rn = euler_to_matrix(d[:, 3], d[:, 4], d[:, 5])
    uR = u[:3, :3]
    step = u[:3, 3] + d[:, :3] @ uR.T
    t_new = t + np.einsum("nij,nj->ni", R, step)
    R_new = np.matmul(R @ uR, Rn)
    return R_new, t_new
