"""SE(3), quaternions, Euler angles in the NCLT convention, and pose interpolation.

Conventions (DESIGN §3):
- `T_a_b` is a (4, 4) homogeneous matrix mapping points of frame b into frame a;
  batched forms are (N, 4, 4).
- Quaternions are (x, y, z, w), unit norm, float64; batched forms are (N, 4).
- Euler angles follow NCLT: R = Rz(heading) · Ry(pitch) · Rx(roll), radians.
- NCLT's z-down frames convert to REP-103 with F = diag(1, -1, -1):
  points p' = F p, poses T' = F T F.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: NED / body-z-down -> REP-103 axis flip (its own inverse).
F_NED_TO_REP103: Array = np.diag([1.0, -1.0, -1.0])


def euler_to_matrix(roll: Array | float, pitch: Array | float, heading: Array | float) -> Array:
    """R = Rz(heading) · Ry(pitch) · Rx(roll). Inputs broadcast; returns (..., 3, 3)."""
    r, p, h = np.broadcast_arrays(
        np.asarray(roll, float), np.asarray(pitch, float), np.asarray(heading, float)
    )
    cr, sr = np.cos(r), np.sin(r)
    cp, sp = np.cos(p), np.sin(p)
    ch, sh = np.cos(h), np.sin(h)
    R = np.empty(r.shape + (3, 3))
    R[..., 0, 0] = ch * cp
    R[..., 0, 1] = ch * sp * sr - sh * cr
    R[..., 0, 2] = ch * sp * cr + sh * sr
    R[..., 1, 0] = sh * cp
    R[..., 1, 1] = sh * sp * sr + ch * cr
    R[..., 1, 2] = sh * sp * cr - ch * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrix_to_euler(R: Array) -> Array:
    """Inverse of `euler_to_matrix`: (..., 3, 3) -> (..., 3) as (roll, pitch, heading).

    Pitch is in [-pi/2, pi/2]; at gimbal lock roll is set to 0.
    """
    R = np.asarray(R, float)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    heading = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    locked = np.abs(R[..., 2, 0]) > 1.0 - 1e-12
    if np.any(locked):
        roll = np.where(locked, 0.0, roll)
        heading = np.where(locked, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), heading)
    return np.stack([roll, pitch, heading], axis=-1)


def quat_to_matrix(q: Array) -> Array:
    """(..., 4) quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices. Normalises first."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: Array) -> Array:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w) with w >= 0.

    Shepperd's method: picks the numerically largest of w, x, y, z per matrix.
    """
    R = np.asarray(R, float)
    if R.shape == (3, 3):
        return _matrix_to_quat_one(R)
    shape = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    cand = np.stack([tr, M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((M.shape[0], 4))
    i = k == 0
    s = np.sqrt(np.maximum(1.0 + tr[i], 1e-300)) * 2
    q[i] = np.stack(
        [(M[i, 2, 1] - M[i, 1, 2]) / s, (M[i, 0, 2] - M[i, 2, 0]) / s,
         (M[i, 1, 0] - M[i, 0, 1]) / s, 0.25 * s], axis=1)
    i = k == 1
    s = np.sqrt(np.maximum(1.0 + M[i, 0, 0] - M[i, 1, 1] - M[i, 2, 2], 1e-300)) * 2
    q[i] = np.stack(
        [0.25 * s, (M[i, 0, 1] + M[i, 1, 0]) / s, (M[i, 0, 2] + M[i, 2, 0]) / s,
         (M[i, 2, 1] - M[i, 1, 2]) / s], axis=1)
    i = k == 2
    s = np.sqrt(np.maximum(1.0 + M[i, 1, 1] - M[i, 0, 0] - M[i, 2, 2], 1e-300)) * 2
    q[i] = np.stack(
        [(M[i, 0, 1] + M[i, 1, 0]) / s, 0.25 * s, (M[i, 1, 2] + M[i, 2, 1]) / s,
         (M[i, 0, 2] - M[i, 2, 0]) / s], axis=1)
    i = k == 3
    s = np.sqrt(np.maximum(1.0 + M[i, 2, 2] - M[i, 0, 0] - M[i, 1, 1], 1e-300)) * 2
    q[i] = np.stack(
        [(M[i, 0, 2] + M[i, 2, 0]) / s, (M[i, 1, 2] + M[i, 2, 1]) / s, 0.25 * s,
         (M[i, 1, 0] - M[i, 0, 1]) / s], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(shape + (4,))


def _matrix_to_quat_one(R: Array) -> Array:
    """Shepperd's method for one matrix in plain floats: the batched path costs ~100 µs per call in
    numpy overhead, and single poses are converted per message on hot paths (replay, nodes)."""
    m00, m01, m02 = float(R[0, 0]), float(R[0, 1]), float(R[0, 2])
    m10, m11, m12 = float(R[1, 0]), float(R[1, 1]), float(R[1, 2])
    m20, m21, m22 = float(R[2, 0]), float(R[2, 1]), float(R[2, 2])
    tr = m00 + m11 + m22
    k = max(range(4), key=(tr, m00, m11, m22).__getitem__)  # first maximum, as np.argmax
    if k == 0:
        s = math.sqrt(max(1.0 + tr, 1e-300)) * 2
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif k == 1:
        s = math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300)) * 2
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif k == 2:
        s = math.sqrt(max(1.0 + m11 - m00 - m22, 1e-300)) * 2
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = math.sqrt(max(1.0 + m22 - m00 - m11, 1e-300)) * 2
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[3] < 0 else 1.0
    return np.array([sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n])


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product a ⊗ b of (..., 4) quaternions (x, y, z, w)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack(
        [aw * bx + ax * bw + ay * bz - az * by,
         aw * by - ax * bz + ay * bw + az * bx,
         aw * bz + ax * by - ay * bx + az * bw,
         aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def make_transform(R: Array, t: Array) -> Array:
    """Compose (..., 3, 3) rotations and (..., 3) translations into (..., 4, 4) transforms."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: Array) -> Array:
    """Inverse of rigid (..., 4, 4) transforms, using R^T rather than a general inverse."""
    T = np.asarray(T, float)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    t = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    return make_transform(Rt, t)


def transform_points(T: Array, points: Array) -> Array:
    """Apply a (4, 4) transform to (N, 3) points; returns (N, 3) float64."""
    T = np.asarray(T, float)
    return np.asarray(points, float) @ T[:3, :3].T + T[:3, 3]


def xyzrph_to_matrix(xyzrph: Array) -> Array:
    """(..., 6) rows of x, y, z, roll, pitch, heading (NCLT) -> (..., 4, 4) transforms."""
    v = np.asarray(xyzrph, float)
    return make_transform(euler_to_matrix(v[..., 3], v[..., 4], v[..., 5]), v[..., :3])


def matrix_to_xyzrph(T: Array) -> Array:
    """(..., 4, 4) transforms -> (..., 6) x, y, z, roll, pitch, heading."""
    T = np.asarray(T, float)
    return np.concatenate([T[..., :3, 3], matrix_to_euler(T[..., :3, :3])], axis=-1)


def ned_to_rep103_transform(T: Array) -> Array:
    """Pose between two z-down frames -> the same pose between their REP-103 twins: F·T·F."""
    F = make_transform(F_NED_TO_REP103, np.zeros(3))
    return F @ np.asarray(T, float) @ F


def ned_to_rep103_points(points: Array) -> Array:
    """(N, 3) points in a z-down frame -> REP-103 (x, -y, -z). Keeps the input dtype."""
    p = np.asarray(points)
    return p * np.array([1, -1, -1], dtype=p.dtype)


def slerp(q0: Array, q1: Array, s: Array) -> Array:
    """Spherical interpolation between (..., 4) quaternions at fractions s (...) in [0, 1].

    Takes the short way round (flips q1 when the dot product is negative).
    """
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    s = np.asarray(s, float)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-9
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_transforms(t_query: NDArray[np.int64], t: NDArray[np.int64], T: Array) -> Array:
    """Interpolate poses at query times: linear in position, slerp in rotation.

    t (M,) strictly increasing sample times, T (M, 4, 4) poses, t_query (K,) within
    [t[0], t[-1]] (the caller drops queries outside; this raises ValueError on them).
    Times are integers (ns or µs); fractions are computed in float64 from differences.
    Returns (K, 4, 4).
    """
    t = np.asarray(t)
    tq = np.asarray(t_query)
    if t.ndim != 1 or len(t) < 1 or T.shape != (len(t), 4, 4):
        raise ValueError(f"interpolate_transforms: t {t.shape} and T {T.shape} disagree")
    if np.any(tq < t[0]) or np.any(tq > t[-1]):
        raise ValueError("interpolate_transforms: query time outside the sample span")
    if len(t) == 1:
        return np.repeat(T[:1], len(tq), axis=0)
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    span = (t[i + 1] - t[i]).astype(float)
    s = (tq - t[i]).astype(float) / span
    p = T[i, :3, 3] * (1.0 - s)[:, None] + T[i + 1, :3, 3] * s[:, None]
    q = slerp(matrix_to_quat(T[i, :3, :3]), matrix_to_quat(T[i + 1, :3, :3]), s)
    return make_transform(quat_to_matrix(q), p)


def rotation_angle(R_a: Array, R_b: Array) -> Array:
    """Angle (rad) of the relative rotation R_a^T R_b, for (..., 3, 3) inputs."""
    R = np.swapaxes(np.asarray(R_a, float), -1, -2) @ np.asarray(R_b, float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def wrap_angle(a: Array | float) -> Array:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid pose as on the wire: position (3,) float64 metres, quaternion (4,) (x, y, z, w)."""

    position: Array
    quaternion: Array

    def __post_init__(self) -> None:
        p = np.asarray(self.position, dtype=np.float64).reshape(3)
        q = np.asarray(self.quaternion, dtype=np.float64).reshape(4)
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "quaternion", q)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    @staticmethod
    def from_matrix(T: Array) -> Pose:
        T = np.asarray(T, float)
        return Pose(T[:3, 3].copy(), matrix_to_quat(T[:3, :3]))

    def matrix(self) -> Array:
        return make_transform(quat_to_matrix(self.quaternion), self.position)

    def yaw(self) -> float:
        return float(matrix_to_euler(quat_to_matrix(self.quaternion))[2])

    def allclose(self, other: Pose, atol: float = 1e-9) -> bool:
        """Same pose within atol (q and -q are the same rotation)."""
        dq = min(np.abs(self.quaternion - other.quaternion).max(),
                 np.abs(self.quaternion + other.quaternion).max())
        return bool(np.allclose(self.position, other.position, atol=atol) and dq <= atol)
