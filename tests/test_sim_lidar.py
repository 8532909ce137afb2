"""The simulated HDL-32E: laser table, mounting, and ray-casts of scenes with known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import F_NED_TO_REP103, invert_transform, make_transform, transform_points
from common.nclt import decode_velodyne_records_ned, encode_velodyne_records
from services.sim.config import LidarConfig
from services.sim.lidar import (
    LASER_ELEVATION_DEG,
    RING_OF_LASER,
    T_BASE_SENSOR,
    T_BODY_SENSOR,
    SimScene,
    ray_pattern,
    simulate_scans,
)
from services.sim.meshes import Kind, Mesh, boxes, heightfield

NOISE = 0.02
QUANT = 0.005 * np.sqrt(3) / 2  # worst-case fixed-point rounding of a point


def _ground(size: float = 400.0) -> Mesh:
    h = np.zeros((3, 3))
    return heightfield(-size / 2, -size / 2, size / 2, h)


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.35, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([x, y, z]))


def _cast(mesh: Mesh, T: np.ndarray, cfg: LidarConfig, seed: int = 0) -> tuple:
    scene = SimScene(mesh)
    pat = ray_pattern(cfg.azimuth_step_deg)
    scan = simulate_scans(scene, T[None], pat, cfg, [np.random.default_rng(seed)])[0]
    return scan, pat


def _to_map(T_map_base: np.ndarray, points_body_ned: np.ndarray) -> np.ndarray:
    return transform_points(T_map_base, points_body_ned @ F_NED_TO_REP103.T)


def test_laser_table_matches_nclt() -> None:
    # NCLT_FORMAT.md: by laser id -30.67, -9.33, -29.33, -8.00, -28.00, -6.67, ..., -10.67, +10.67.
    expect = {0: -30.67, 1: -9.33, 2: -29.33, 3: -8.00, 4: -28.00, 5: -6.67, 30: -10.67, 31: 10.67}
    for i, e in expect.items():
        assert LASER_ELEVATION_DEG[i] == pytest.approx(e, abs=0.01)
    order = np.argsort(LASER_ELEVATION_DEG)
    assert order.tolist() == list(range(0, 32, 2)) + list(range(1, 32, 2))
    assert sorted(RING_OF_LASER.tolist()) == list(range(32))
    assert np.allclose(np.diff(np.sort(LASER_ELEVATION_DEG)), 41.34 / 31)


def test_ray_pattern_elevations_and_order() -> None:
    pat = ray_pattern(2.0)
    assert pat.n_rays == 180 * 32
    assert np.allclose(np.linalg.norm(pat.dirs_sensor, axis=1), 1.0)
    # Sensor frame is z down: elevation = asin(-z).
    el = np.degrees(np.arcsin(-pat.dirs_sensor[:, 2]))
    assert np.allclose(el, LASER_ELEVATION_DEG[pat.laser_id], atol=1e-9)
    assert pat.laser_id[:32].tolist() == list(range(32))  # one firing: all lasers in id order


def test_mounting_is_the_nclt_extrinsic() -> None:
    # ~0.96 m above the body origin, yawed -90.7 degrees.
    assert T_BODY_SENSOR[2, 3] == pytest.approx(-0.957)
    assert T_BASE_SENSOR[2, 3] == pytest.approx(0.957)
    yaw = np.degrees(np.arctan2(T_BODY_SENSOR[1, 0], T_BODY_SENSOR[0, 0]))
    assert yaw == pytest.approx(-90.703, abs=1e-6)


def test_ground_plane_ranges_and_elevations() -> None:
    cfg = LidarConfig(azimuth_step_deg=2.0, dropout=0.0)
    T = _pose(z=0.35, yaw=0.4)
    scan, _pat = _cast(_ground(), T, cfg)
    assert len(scan.points_body_ned) > 1000
    assert np.all(scan.kind == Kind.GROUND)
    p_map = _to_map(T, scan.points_body_ned)
    # Points lie on the plane z = 0 within range noise (along a slanted ray) + rounding.
    assert np.max(np.abs(p_map[:, 2])) < 4 * NOISE + QUANT
    # Only downward lasers hit the ground; upward ones see sky and return nothing.
    assert set(np.unique(scan.laser_id)) <= {i for i in range(32) if LASER_ELEVATION_DEG[i] < 0}
    # Directions in the sensor frame are the lasers' elevations (noise is along the ray).
    p_s = transform_points(invert_transform(T_BODY_SENSOR), scan.points_body_ned)
    r = np.linalg.norm(p_s, axis=1)
    el = np.degrees(np.arcsin(-p_s[:, 2] / r))
    far = r > 3.0
    assert np.max(np.abs(el[far] - LASER_ELEVATION_DEG[scan.laser_id[far]])) < np.degrees(QUANT / 3.0) + 1e-3
    # Range = where that ray meets the plane.
    T_ms = T @ T_BASE_SENSOR
    d_map = (p_s / r[:, None]) @ T_ms[:3, :3].T
    t_plane = -T_ms[2, 3] / d_map[:, 2]
    err = r - t_plane
    assert np.max(np.abs(err)) < 5 * NOISE + QUANT
    assert 0.6 * NOISE < np.std(err) < 1.4 * NOISE


def test_wall_at_ten_metres() -> None:
    cfg = LidarConfig(azimuth_step_deg=1.0, dropout=0.0)
    wall = boxes([10.2, 0.0], 0.0, [0.4, 60.0, 8.0], -1.0, Kind.BUILDING, 100)
    T = _pose(z=0.35)
    scan, _ = _cast(Mesh.concat([_ground(), wall]), T, cfg)
    on_wall = scan.kind == Kind.BUILDING
    assert on_wall.sum() > 200
    p = _to_map(T, scan.points_body_ned[on_wall])
    assert np.max(np.abs(p[:, 0] - 10.0)) < 5 * NOISE + QUANT
    assert p[:, 2].max() < 7.0 + 0.1
    # Perpendicular hits are brighter than grazing ones (intensity by incidence).
    ang = np.abs(np.arctan2(p[:, 1], p[:, 0]))
    inten = scan.intensity[on_wall].astype(float)
    assert inten[ang < 0.3].mean() > inten[ang > 1.0].mean()


def test_far_points_beyond_63_8_m_are_kept_and_decode() -> None:
    cfg = LidarConfig(azimuth_step_deg=1.0, dropout=0.0)
    wall = boxes([85.0, 0.0], 0.0, [1.0, 120.0, 30.0], -1.0, Kind.BUILDING, 200)
    T = _pose(z=0.35)
    scan, _ = _cast(Mesh.concat([_ground(), wall]), T, cfg)
    pts = scan.points_body_ned
    far = np.abs(pts).max(axis=1) > 63.835
    assert far.sum() > 50
    assert np.linalg.norm(pts, axis=1).max() <= cfg.max_range_m + 0.1
    # Round trip through the NCLT fixed point: unsigned decode gives the far points back.
    back, _, _ = decode_velodyne_records_ned(encode_velodyne_records(pts, scan.intensity, scan.laser_id))
    assert np.max(np.abs(back - pts)) <= 0.0025 + 1e-9
    assert back[:, 0].max() > 80.0


def test_nothing_beyond_max_range_nor_representable_bounds() -> None:
    cfg = LidarConfig(azimuth_step_deg=1.0, dropout=0.0, max_range_m=50.0)
    wall = boxes([70.0, 0.0], 0.0, [1.0, 200.0, 30.0], -1.0, Kind.BUILDING, 200)
    scan, _ = _cast(Mesh.concat([_ground(), wall]), _pose(), cfg)
    assert not np.any(scan.kind == Kind.BUILDING)
    p_s = transform_points(invert_transform(T_BODY_SENSOR), scan.points_body_ned)
    assert np.linalg.norm(p_s, axis=1).max() <= 50.0 + 0.01


def test_semi_transparent_fence_lets_some_rays_through() -> None:
    cfg = LidarConfig(azimuth_step_deg=0.5, dropout=0.0)
    fence = boxes([8.0, 0.0], 0.0, [0.06, 40.0, 3.0], -0.1, Kind.FENCE, 120, opacity=128)
    wall = boxes([15.0, 0.0], 0.0, [0.5, 80.0, 6.0], -0.1, Kind.BUILDING, 100)
    scan, _ = _cast(Mesh.concat([fence, wall]), _pose(z=1.0), cfg)
    # Rays crossing the fence face two of its sides: P(return from it) = 1 - (1 - 128/255)^2.
    T = _pose(z=1.0)
    p = _to_map(T, scan.points_body_ned)
    # Select by ray (where it crosses x = 8), not by where it ended, so both outcomes count.
    o = (T @ T_BASE_SENSOR)[:3, 3]
    u = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    s = (8.0 - o[0]) / u[:, 0]
    y8, z8 = o[1] + s * u[:, 1], o[2] + s * u[:, 2]
    window = (u[:, 0] > 0) & (np.abs(y8) < 5.0) & (z8 > 1.0) & (z8 < 2.5)
    assert window.sum() > 500
    share = np.mean(scan.kind[window] == Kind.FENCE)
    expect = 1 - (1 - 128 / 255) ** 2
    assert abs(share - expect) < 0.08
    assert np.any(scan.kind[window] == Kind.BUILDING)


def test_batching_does_not_change_scans() -> None:
    cfg = LidarConfig(azimuth_step_deg=2.0)
    mesh = Mesh.concat([_ground(), boxes([[12.0, 3.0], [-6.0, -9.0]], [0.3, 1.0], [[4, 6, 5], [3, 3, 9]],
                                         -0.5, Kind.BUILDING, 90)])
    scene = SimScene(mesh)
    pat = ray_pattern(cfg.azimuth_step_deg)
    poses = np.stack([_pose(x=0.5 * k, yaw=0.2 * k) for k in range(3)])
    together = simulate_scans(scene, poses, pat, cfg, [np.random.default_rng(k) for k in range(3)])
    for k in range(3):
        alone = simulate_scans(scene, poses[k:k + 1], pat, cfg, [np.random.default_rng(k)])[0]
        assert np.array_equal(alone.points_body_ned, together[k].points_body_ned)
        assert np.array_equal(alone.intensity, together[k].intensity)
        assert np.array_equal(alone.laser_id, together[k].laser_id)


def test_dropout_rate() -> None:
    cfg0 = LidarConfig(azimuth_step_deg=2.0, dropout=0.0)
    cfg1 = LidarConfig(azimuth_step_deg=2.0, dropout=0.2)
    n0 = len(_cast(_ground(), _pose(), cfg0)[0].points_body_ned)
    n1 = len(_cast(_ground(), _pose(), cfg1)[0].points_body_ned)
    assert n1 / n0 == pytest.approx(0.8, abs=0.03)


def test_fused_sensor_model_matches_the_numpy_reference() -> None:
    from services.sim.config import config_for
    from services.sim.core import plan_sessions, session_scene
    from services.sim.sensor_model import sensor_model, sensor_model_reference
    from services.sim.worlds import generate_world

    cfg = config_for("tiny")
    world = generate_world(cfg.world, 0)
    plan = plan_sessions(world, cfg)["2012-08-20"]  # summer: crowns, cars, a construction site
    scene = session_scene(world, cfg, plan.spec)
    pat = ray_pattern(cfg.lidar.azimuth_step_deg)
    captured = {}

    def capture(h, sa, c, tbs):  # type: ignore[no-untyped-def]
        captured["args"] = (h, sa, c, tbs)
        return sensor_model(h, sa, c, tbs)

    poses = plan.T_map_base_scans[:4]
    simulate_scans(scene, poses, pat, cfg.lidar, [np.random.default_rng(k) for k in range(4)], model=capture)
    h, sa, c, tbs = captured["args"]
    k1, p1, i1, d1 = sensor_model(h, sa, c, tbs)
    k0, p0, i0, d0 = sensor_model_reference(h, sa, c, tbs)
    assert k0.sum() > 10_000
    assert np.mean(k0 != k1) < 1e-4  # float rounding at a threshold may flip a rare ray
    both = k0 & k1
    assert np.max(np.abs(p0[both] - p1[both])) < 1e-9
    assert np.max(np.abs(i0[both].astype(int) - i1[both].astype(int))) <= 1
    assert np.array_equal(d0[both], d1[both])
    assert {int(Kind.CANOPY), int(Kind.GROUND), int(Kind.BUILDING)} <= set(np.unique(d1[k1]).tolist())
