"""common.geometry: the NCLT Euler convention, rotation representations, NED -> REP-103, and pose
interpolation, checked against hand-computed matrices and seeded random rotations."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import (
    Pose,
    euler_to_matrix,
    interpolate_transforms,
    invert_transform,
    make_transform,
    matrix_to_euler,
    matrix_to_quat,
    matrix_to_xyzrph,
    ned_to_rep103_points,
    ned_to_rep103_transform,
    quat_multiply,
    quat_to_matrix,
    rotation_angle,
    slerp,
    transform_points,
    wrap_angle,
    xyzrph_to_matrix,
)

D90 = np.pi / 2


def Rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_rotations(n: int, seed: int) -> np.ndarray:
    """Uniform random rotations from normalised Gaussian quaternions, as (n, 3, 3)."""
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


# ---------------------------------------------------------------- Euler convention
def test_heading_90_maps_x_to_y() -> None:
    R = euler_to_matrix(0.0, 0.0, D90)
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_pitch_90_maps_x_to_minus_z_and_roll_90_maps_y_to_z() -> None:
    np.testing.assert_allclose(euler_to_matrix(0.0, D90, 0.0) @ [1, 0, 0], [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(euler_to_matrix(D90, 0.0, 0.0) @ [0, 1, 0], [0, 0, 1], atol=1e-15)


def test_euler_is_Rz_Ry_Rx_hand_computed() -> None:
    r, p, h = 0.1, -0.4, 2.5
    np.testing.assert_allclose(euler_to_matrix(r, p, h), Rz(h) @ Ry(p) @ Rx(r), atol=1e-15)
    # the other order differs: the convention matters
    assert np.abs(euler_to_matrix(r, p, h) - Rx(r) @ Ry(p) @ Rz(h)).max() > 0.1
    # roll then pitch then heading, applied to a vector: 30° about x, then 90° about y, then 90° about z
    v = np.array([0.0, 1.0, 0.0])
    vr = np.array([0.0, np.cos(np.pi / 6), np.sin(np.pi / 6)])  # after roll 30°
    vp = np.array([vr[2], vr[1], -vr[0]])  # after pitch 90°: (x, y, z) -> (z, y, -x)
    vh = np.array([-vp[1], vp[0], vp[2]])  # after heading 90°: (x, y, z) -> (-y, x, z)
    np.testing.assert_allclose(euler_to_matrix(np.pi / 6, D90, D90) @ v, vh, atol=1e-15)


def test_euler_broadcasts() -> None:
    h = np.linspace(-3, 3, 7)
    R = euler_to_matrix(0.2, -0.1, h)
    assert R.shape == (7, 3, 3)
    for i in range(7):
        np.testing.assert_allclose(R[i], Rz(h[i]) @ Ry(-0.1) @ Rx(0.2), atol=1e-15)


def test_matrix_euler_round_trip_random() -> None:
    rng = np.random.default_rng(1)
    e = np.column_stack([rng.uniform(-np.pi, np.pi, 500), rng.uniform(-1.5, 1.5, 500),
                         rng.uniform(-np.pi, np.pi, 500)])
    back = matrix_to_euler(euler_to_matrix(e[:, 0], e[:, 1], e[:, 2]))
    np.testing.assert_allclose(back, e, atol=1e-9)
    R = random_rotations(500, 2)
    e2 = matrix_to_euler(R)
    assert np.all(np.abs(e2[:, 1]) <= np.pi / 2)
    np.testing.assert_allclose(euler_to_matrix(e2[:, 0], e2[:, 1], e2[:, 2]), R, atol=1e-9)


@pytest.mark.parametrize("pitch", [D90, -D90])
def test_gimbal_lock_reconstructs_the_matrix(pitch: float) -> None:
    R = euler_to_matrix(0.3, pitch, 1.0)
    e = matrix_to_euler(R)
    assert e[0] == 0.0 and e[1] == pytest.approx(pitch)
    np.testing.assert_allclose(euler_to_matrix(*e), R, atol=1e-12)


# ---------------------------------------------------------------- quaternions
def test_quaternion_hand_values() -> None:
    s = 2**-0.5
    np.testing.assert_allclose(matrix_to_quat(Rz(D90)), [0, 0, s, s], atol=1e-15)
    np.testing.assert_allclose(matrix_to_quat(Rx(D90)), [s, 0, 0, s], atol=1e-15)
    np.testing.assert_allclose(matrix_to_quat(np.eye(3)), [0, 0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix([0, 0, s, s]), Rz(D90), atol=1e-15)
    # quat_to_matrix normalises its input
    np.testing.assert_allclose(quat_to_matrix([0, 0, 3.0, 3.0]), Rz(D90), atol=1e-15)


def test_matrix_quat_round_trips_random() -> None:
    R = random_rotations(1000, 3)
    q = matrix_to_quat(R)
    assert q.shape == (1000, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
    # quat -> matrix -> quat returns the same quaternion up to the sign fixed by w >= 0
    q0 = np.random.default_rng(4).normal(size=(1000, 4))
    q0 /= np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = matrix_to_quat(quat_to_matrix(q0))
    np.testing.assert_allclose(q1, q0 * np.sign(q0[:, 3:4]), atol=1e-12)
    # and euler -> matrix -> quat -> matrix -> euler
    e = matrix_to_euler(quat_to_matrix(q1))
    np.testing.assert_allclose(euler_to_matrix(e[:, 0], e[:, 1], e[:, 2]), quat_to_matrix(q0), atol=1e-9)


def test_quaternion_sign_w_non_negative_for_every_shepperd_branch() -> None:
    # rotations near pi about each axis exercise the x, y, z branches of Shepperd's method
    mats = [Rx(np.pi - 0.1), Ry(np.pi - 0.1), Rz(np.pi - 0.1), Rx(-(np.pi - 0.1)), Rz(-3.0) @ Ry(0.2),
            euler_to_matrix(3.0, 0.1, -3.0)]
    for R in mats:
        q = matrix_to_quat(R)
        assert q[3] >= 0
        np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
    batched = matrix_to_quat(np.stack(mats).reshape(2, 3, 3, 3))
    assert batched.shape == (2, 3, 4) and np.all(batched[..., 3] >= 0)


def test_quat_multiply_composes_rotations() -> None:
    Ra, Rb = random_rotations(2, 5)
    qa, qb = matrix_to_quat(Ra), matrix_to_quat(Rb)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(qa, qb)), Ra @ Rb, atol=1e-12)


# ---------------------------------------------------------------- transforms
def test_invert_transform() -> None:
    R = random_rotations(20, 6)
    t = np.random.default_rng(7).normal(0, 10, (20, 3))
    T = make_transform(R, t)
    Ti = invert_transform(T)
    np.testing.assert_allclose(Ti @ T, np.broadcast_to(np.eye(4), (20, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-12)
    # hand value: heading 90° at (1, 2, 0): the inverse maps (1, 2, 0) to the origin, (1, 3, 0) to +x
    T1 = xyzrph_to_matrix(np.array([1.0, 2.0, 0.0, 0.0, 0.0, D90]))
    np.testing.assert_allclose(transform_points(invert_transform(T1), np.array([[1.0, 2.0, 0.0], [1.0, 3.0, 0.0]])),
                               [[0, 0, 0], [1, 0, 0]], atol=1e-12)


def test_xyzrph_round_trip() -> None:
    v = np.array([[1.0, -2.0, 3.0, 0.1, -0.2, 2.9], [0.0, 0.0, 0.0, 0.0, 0.0, -3.1]])
    T = xyzrph_to_matrix(v)
    np.testing.assert_allclose(T[0, :3, :3], Rz(2.9) @ Ry(-0.2) @ Rx(0.1), atol=1e-15)
    np.testing.assert_allclose(matrix_to_xyzrph(T), v, atol=1e-12)


def test_ned_heading_90_is_east_and_rep103_yaw_minus_90() -> None:
    # NED world: x North, y East, z down. 10 m N, 20 m E, 1 m above ground, heading 90° = facing East.
    T_ned = xyzrph_to_matrix(np.array([10.0, 20.0, -1.0, 0.0, 0.0, D90]))
    np.testing.assert_allclose(T_ned[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-15)  # body x points East
    T = ned_to_rep103_transform(T_ned)
    F = np.diag([1.0, -1.0, -1.0, 1.0])
    np.testing.assert_allclose(T, F @ T_ned @ F, atol=1e-15)
    # REP-103 twin: x North, y West, z up. East is -y, so the robot's yaw is -90°.
    np.testing.assert_allclose(T[:3, 3], [10.0, -20.0, 1.0])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, -1, 0], atol=1e-15)
    assert matrix_to_xyzrph(T)[5] == pytest.approx(-D90)
    # a point 1 m ahead in the z-down body frame is 1 m further East, in both worlds
    p_body_ned = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(transform_points(T, ned_to_rep103_points(p_body_ned)),
                               ned_to_rep103_points(transform_points(T_ned, p_body_ned)), atol=1e-12)
    # F is its own inverse: twice converts back
    np.testing.assert_allclose(ned_to_rep103_transform(T), T_ned, atol=1e-15)


def test_ned_points_keep_dtype() -> None:
    p = np.array([[1.0, 2.0, 3.0]], np.float32)
    out = ned_to_rep103_points(p)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, [[1.0, -2.0, -3.0]])


def test_rotation_angle_and_wrap() -> None:
    assert rotation_angle(np.eye(3), Rz(0.3)) == pytest.approx(0.3)
    assert rotation_angle(Rx(0.2), Rx(-0.5)) == pytest.approx(0.7)
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi / 2, 0.1]), [-np.pi, -np.pi, -np.pi / 2, 0.1])


# ---------------------------------------------------------------- interpolation
def _poses(xyzrph: list[list[float]]) -> np.ndarray:
    return xyzrph_to_matrix(np.array(xyzrph, float))


def test_interpolate_at_samples_and_midway() -> None:
    t = np.array([1_000, 2_000, 4_000], np.int64)
    T = _poses([[0, 0, 0, 0, 0, 0], [1, 2, 0, 0, 0, 0.4], [3, 2, 1, 0.2, 0, 0.4]])
    at = interpolate_transforms(t, t, T)
    np.testing.assert_allclose(at, T, atol=1e-12)
    mid = interpolate_transforms(np.array([1_500, 3_000, 3_500]), t, T)
    np.testing.assert_allclose(mid[0, :3, 3], [0.5, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(mid[0, :3, :3], Rz(0.2), atol=1e-12)
    np.testing.assert_allclose(mid[1, :3, 3], [2.0, 2.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(mid[1, :3, :3], Rz(0.4) @ Rx(0.1), atol=1e-12)
    np.testing.assert_allclose(mid[2, :3, 3], [2.5, 2.0, 0.75], atol=1e-12)


def test_interpolate_with_ns_stamps_keeps_precision() -> None:
    t0 = 1_326_030_975_726_043_000
    t = np.array([t0, t0 + 10_000_000], np.int64)
    T = _poses([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]])
    out = interpolate_transforms(np.array([t0 + 1, t0 + 2_500_000]), t, T)
    np.testing.assert_allclose(out[:, 0, 3], [1e-7, 0.25], rtol=1e-9)


def test_interpolate_across_yaw_wrap_takes_the_short_way() -> None:
    t = np.array([0, 10])
    T = _poses([[0, 0, 0, 0, 0, np.radians(179)], [2, 0, 0, 0, 0, np.radians(-179)]])
    out = interpolate_transforms(np.array([5, 9]), t, T)
    yaw = matrix_to_xyzrph(out)[:, 5]
    assert abs(wrap_angle(yaw[0] - np.pi)) < 1e-9  # 180°, not 0°
    assert np.degrees(wrap_angle(yaw[1] - np.radians(179))) == pytest.approx(1.8, abs=1e-9)  # 0.9 of the 2° arc
    np.testing.assert_allclose(out[0, :3, 3], [1, 0, 0], atol=1e-12)


def test_interpolate_outside_span_raises() -> None:
    t = np.array([100, 200])
    T = _poses([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]])
    for q in ([99], [201], [150, 250]):
        with pytest.raises(ValueError, match="outside"):
            interpolate_transforms(np.array(q), t, T)
    with pytest.raises(ValueError, match="disagree"):
        interpolate_transforms(np.array([150]), t, T[:1])
    # a single sample answers only at its own time
    np.testing.assert_allclose(interpolate_transforms(np.array([100]), t[:1], T[:1]), T[:1])
    with pytest.raises(ValueError):
        interpolate_transforms(np.array([101]), t[:1], T[:1])


def test_slerp_endpoints_and_midpoint() -> None:
    q0 = matrix_to_quat(Rz(0.2))
    q1 = matrix_to_quat(Rz(1.0) @ Rx(0.5))
    np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, 1.0), q1, atol=1e-12)
    # the midpoint is equally far (half the angle) from both ends
    qm = slerp(q0, q1, 0.5)
    full = rotation_angle(quat_to_matrix(q0), quat_to_matrix(q1))
    assert rotation_angle(quat_to_matrix(q0), quat_to_matrix(qm)) == pytest.approx(full / 2)
    assert rotation_angle(quat_to_matrix(qm), quat_to_matrix(q1)) == pytest.approx(full / 2)
    # q and -q are one rotation: slerp to -q1 ends at the same rotation, by the short way
    np.testing.assert_allclose(quat_to_matrix(slerp(q0, -q1, 0.5)), quat_to_matrix(qm), atol=1e-12)
    # identical inputs (sin θ = 0) do not divide by zero
    np.testing.assert_allclose(slerp(q0, q0, np.array([0.0, 0.3, 1.0])), np.tile(q0, (3, 1)), atol=1e-12)


def test_pose_matrix_round_trip() -> None:
    T = xyzrph_to_matrix(np.array([1.0, 2.0, 3.0, 0.1, 0.2, -2.0]))
    p = Pose.from_matrix(T)
    assert p.quaternion[3] >= 0
    np.testing.assert_allclose(p.matrix(), T, atol=1e-12)
    assert p.yaw() == pytest.approx(-2.0)
    assert p.allclose(Pose(p.position, -p.quaternion))
    assert not p.allclose(Pose(p.position + [0, 0, 1e-3], p.quaternion))
    ident = Pose.identity()
    np.testing.assert_array_equal(ident.matrix(), np.eye(4))
