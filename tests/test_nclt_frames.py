"""NED -> REP-103 conversion of poses and covariances, Euler convention, interpolation and composition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.errors import DatasetError
from common.geometry import (
    matrix_to_xyzrph,
    ned_to_rep103_transform,
    rotation_angle,
    transform_points,
    xyzrph_to_matrix,
)
from common.nclt import (
    J_NED_TO_REP103,
    PoseTrack,
    compose_relative,
    cov_ned_to_rep103,
    read_odometry_relative,
    read_pose_track,
    utime_to_ns,
    write_odometry_mu_relative,
    xyzrph_ned_to_T_rep103,
)

FIXTURES = Path(__file__).parent / "fixtures" / "nclt"


def test_heading_90_ned_is_facing_east_and_yaw_minus_90_in_rep103() -> None:
    # NED pose: 10 m North, 20 m East, 1 m up (z = -1), heading 90° (facing East).
    T = xyzrph_ned_to_T_rep103(np.array([[10.0, 20.0, -1.0, 0.0, 0.0, np.pi / 2]]))[0]
    expected = np.array([
        [0.0, 1.0, 0.0, 10.0],
        [-1.0, 0.0, 0.0, -20.0],
        [0.0, 0.0, 1.0, 1.0],
        [0.0, 0.0, 0.0, 1.0],
    ])
    np.testing.assert_allclose(T, expected, atol=1e-15)
    assert matrix_to_xyzrph(T)[5] == pytest.approx(-np.pi / 2)
    # A point 1 m ahead of the robot is 1 m further East: NED (10, 21, -1) = REP-103 (10, -21, 1).
    np.testing.assert_allclose(transform_points(T, np.array([[1.0, 0.0, 0.0]]))[0], [10.0, -21.0, 1.0])
    # 2 m to the robot's left (REP-103 +y) is North-ward when facing East.
    np.testing.assert_allclose(transform_points(T, np.array([[0.0, 2.0, 0.0]]))[0], [12.0, -20.0, 1.0])


def test_F_T_F_equals_flipping_y_z_pitch_heading() -> None:
    rng = np.random.default_rng(20)
    x = np.column_stack([rng.normal(size=(20, 3)) * 50, rng.uniform(-0.5, 0.5, (20, 2)),
                         rng.uniform(-np.pi, np.pi, 20)])
    T = xyzrph_ned_to_T_rep103(x)
    F = np.diag([1.0, -1.0, -1.0, 1.0])
    np.testing.assert_allclose(T, F @ xyzrph_to_matrix(x) @ F, atol=1e-12)
    np.testing.assert_allclose(T, ned_to_rep103_transform(xyzrph_to_matrix(x)), atol=1e-12)
    np.testing.assert_allclose(T, xyzrph_to_matrix(x * J_NED_TO_REP103), atol=1e-12)


def test_cov_conversion_is_the_jacobian_of_the_pose_conversion() -> None:
    """Numerical Jacobian of xyzrph_ned -> xyzrph_rep103 (through F·T·F) is J; cov' = J C J."""
    x0 = np.array([5.0, -3.0, 0.5, 0.05, -0.1, 2.0])
    eps = 1e-6
    jac = np.empty((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        plus = matrix_to_xyzrph(xyzrph_ned_to_T_rep103((x0 + d)[None])[0])
        minus = matrix_to_xyzrph(xyzrph_ned_to_T_rep103((x0 - d)[None])[0])
        jac[:, k] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(jac, np.diag(J_NED_TO_REP103), atol=1e-7)
    rng = np.random.default_rng(21)
    a = rng.normal(size=(6, 6))
    C = a @ a.T
    np.testing.assert_allclose(cov_ned_to_rep103(C), jac @ C @ jac.T, atol=1e-6)
    got = cov_ned_to_rep103(C)
    assert got[0, 1] == -C[0, 1] and got[1, 2] == C[1, 2] and got[3, 5] == -C[3, 5] and got[4, 5] == C[4, 5]


def test_utime_to_ns() -> None:
    assert utime_to_ns(1326030975726043).item() == 1326030975726043000
    assert utime_to_ns(np.array([1, 2], dtype=np.int64)).dtype == np.int64


def _track(stamps_ns: list[int], xyzrph_ned: np.ndarray) -> PoseTrack:
    return PoseTrack(stamps_ns=np.asarray(stamps_ns, dtype=np.int64), T=xyzrph_ned_to_T_rep103(xyzrph_ned),
                     frame_id="map", child_frame_id="base_link", source=Path("test.csv"))


def test_interpolation_at_and_between_samples() -> None:
    x = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [10.0, -4.0, 2.0, 0.0, 0.0, 0.5],
                  [20.0, -4.0, 2.0, 0.0, 0.0, 0.5]])
    tr = _track([1000, 2000, 4000], x)
    at = tr.interpolate(np.array([1000, 2000, 4000]))
    np.testing.assert_allclose(at, tr.T, atol=1e-12)
    mid = tr.interpolate(np.array([1250, 3000]))
    # Position linear: NED (2.5, -1, 0.5) -> REP-103 (2.5, 1, -0.5); heading 0.125 -> yaw -0.125.
    np.testing.assert_allclose(mid[0, :3, 3], [2.5, 1.0, -0.5], atol=1e-12)
    assert matrix_to_xyzrph(mid[0])[5] == pytest.approx(-0.125, abs=1e-12)
    np.testing.assert_allclose(mid[1, :3, 3], [15.0, 4.0, -2.0], atol=1e-12)
    assert tr.covers(np.array([999, 1000, 4000, 4001])).tolist() == [False, True, True, False]
    with pytest.raises(ValueError):
        tr.interpolate(np.array([4001]))


def test_interpolation_across_yaw_wrap_from_golden_groundtruth() -> None:
    track, n_nan = read_pose_track(FIXTURES / "groundtruth_2012-01-08.csv", "map")
    assert n_nan == 1 and len(track) == 3
    # Between heading 179° and -179° (10 ms apart) the short way passes through 180°, not 0°.
    mid = track.interpolate(np.array([1326030975725000000]))[0]
    np.testing.assert_allclose(mid[:3, 3], [11.5, -20.0, 1.0], atol=1e-12)
    R_180 = np.diag([-1.0, -1.0, 1.0])
    assert rotation_angle(mid[:3, :3], R_180) == pytest.approx(0.0, abs=1e-9)
    quarter = track.interpolate(np.array([1326030975722500000]))[0]
    yaw = matrix_to_xyzrph(quarter)[5]  # NED heading 179.5° -> REP-103 yaw -179.5°
    assert yaw == pytest.approx(np.deg2rad(-179.5), abs=1e-9)


def test_cov_interpolation_is_elementwise_linear() -> None:
    c0, c1 = np.eye(6), 3 * np.eye(6)
    tr = PoseTrack(stamps_ns=np.array([0, 10], dtype=np.int64), T=np.repeat(np.eye(4)[None], 2, 0),
                   frame_id="odom", child_frame_id="base_link", source=Path("o.csv"),
                   cov=np.stack([c0, c1]))
    np.testing.assert_allclose(tr.interpolate_cov(np.array([0, 5, 10])), np.stack([c0, 2 * c0, c1]))
    no_cov = PoseTrack(stamps_ns=tr.stamps_ns, T=tr.T, frame_id="odom", child_frame_id="base_link",
                       source=Path("o.csv"))
    with pytest.raises(DatasetError, match=r"o\.csv"):
        no_cov.interpolate_cov(np.array([5]))


def test_relative_odometry_is_composed_in_se3_not_summed(tmp_path: Path) -> None:
    # Drive 1 m forward, turn left 90° (NED heading -90°), drive 1 m forward: ends at NED (1, -1, 0).
    rel = np.array([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, -np.pi / 2], [1.0, 0, 0, 0, 0, 0]])
    path = tmp_path / "odometry_mu.csv"
    write_odometry_mu_relative(path, np.array([100, 200, 300]), rel)
    track = read_odometry_relative(path)
    assert track.frame_id == "odom" and track.stamps_ns.tolist() == [100_000, 200_000, 300_000]
    # REP-103: left turn is +90° yaw, the end point is 1 m to the left = +y.
    np.testing.assert_allclose(track.T[-1, :3, 3], [1.0, 1.0, 0.0], atol=1e-12)
    assert matrix_to_xyzrph(track.T[-1])[5] == pytest.approx(np.pi / 2)
    # Summing the rows (the bug) would give (2, 0, 0).
    assert not np.allclose(track.T[-1, :3, 3], [2.0, 0.0, 0.0])
    # compose_relative against an obvious reference on random motions.
    rng = np.random.default_rng(22)
    Ts = xyzrph_to_matrix(np.column_stack([rng.normal(size=(6, 3)), rng.normal(size=(6, 3)) * 0.2]))
    ref = np.eye(4)
    for k, Tk in enumerate(compose_relative(Ts)):
        ref = ref @ Ts[k]
        np.testing.assert_allclose(Tk, ref, atol=1e-12)


def test_relative_odometry_rejects_nan_row(tmp_path: Path) -> None:
    path = tmp_path / "odometry_mu.csv"
    rel = np.zeros((3, 6))
    rel[1, 2] = np.nan
    write_odometry_mu_relative(path, np.array([1, 2, 3]), rel)
    with pytest.raises(DatasetError, match=r"odometry_mu\.csv: row 2"):
        read_odometry_relative(path)
