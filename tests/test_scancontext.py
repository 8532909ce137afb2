"""Scan Context (bench/scancontext.py): the descriptor against a slow obvious reference, rotation as a column
shift, yaw recovery by the shift matcher, and retrieval of the nearest database place in a synthetic world."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.scancontext import (
    ScanContextConfig,
    ScanContextDb,
    ScanContextError,
    ring_key,
    scan_context,
    shift_distances,
    travel_subsample,
    yaw_transform,
)
from common.geometry import matrix_to_euler, wrap_angle

CFG = ScanContextConfig()
SECTOR = 2 * math.pi / CFG.n_sectors


def reference_descriptor(points: np.ndarray, cfg: ScanContextConfig) -> np.ndarray:
    """Point by point, as the paper describes it."""
    out = np.zeros((cfg.n_rings, cfg.n_sectors))
    seen = np.zeros((cfg.n_rings, cfg.n_sectors), dtype=bool)
    for x, y, z in points.astype(float).tolist():
        r = math.hypot(x, y)
        if r >= cfg.max_range_m:
            continue
        ring = int(r / (cfg.max_range_m / cfg.n_rings))
        az = math.atan2(y, x) % (2 * math.pi)
        sector = min(int(az / (2 * math.pi / cfg.n_sectors)), cfg.n_sectors - 1)
        h = z + cfg.ground_offset_m
        out[ring, sector] = h if not seen[ring, sector] else max(out[ring, sector], h)
        seen[ring, sector] = True
    return out.astype(np.float32)


def reference_distances(q: np.ndarray, cands: np.ndarray) -> np.ndarray:
    """Every candidate, every shift, every column: mean cosine over the columns non-empty in both."""
    n = q.shape[1]
    out = np.ones((len(cands), n))
    for k, c in enumerate(cands):
        for s in range(n):
            total, used = 0.0, 0
            for j in range(n):
                a, b = q[:, j].astype(float), c[:, (j + s) % n].astype(float)
                na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
                if na > 0 and nb > 0:
                    total += float(a @ b) / (na * nb)
                    used += 1
            if used:
                out[k, s] = 1.0 - total / used
    return out


def rotate_scan(points: np.ndarray, yaw: float) -> np.ndarray:
    """The scan the robot sees after turning by +yaw on the spot: p' = Rz(-yaw) p."""
    return points @ yaw_transform(yaw)[:3, :3].astype(points.dtype)  # row vectors: p Rz(yaw) == Rz(-yaw) p


def world_points(rng: np.random.Generator, n_boxes: int = 80, extent: float = 220.0) -> np.ndarray:
    """A synthetic town in `map` (z up, ground at 0): walls of random boxes sampled as points, and some ground."""
    pts = []
    for _ in range(n_boxes):
        c = rng.uniform(-extent / 2, extent / 2, 2)
        half = rng.uniform(2.0, 9.0, 2)
        h = rng.uniform(2.0, 20.0)
        m = 400
        s = rng.uniform(-1, 1, m)
        side = rng.integers(0, 4, m)
        xy = np.where((side < 2)[:, None], np.c_[s * half[0], np.where(side == 0, half[1], -half[1])],
                      np.c_[np.where(side == 2, half[0], -half[0]), s * half[1]])
        pts.append(np.c_[c + xy, rng.uniform(0, h, m)])
    pts.append(np.c_[rng.uniform(-extent / 2, extent / 2, (4000, 2)), np.zeros(4000)])
    return np.concatenate(pts)


def observe(world: np.ndarray, T_map_base: np.ndarray, rng: np.random.Generator, keep: float = 0.8) -> np.ndarray:
    """A scan from T_map_base: the world points (a random share of them) in base_link, float32."""
    pick = world[rng.random(len(world)) < keep]
    R, t = T_map_base[:3, :3], T_map_base[:3, 3]
    return ((pick - t) @ R).astype(np.float32)


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = yaw_transform(yaw)
    T[:3, 3] = [x, y, CFG.ground_offset_m]
    return T


def test_descriptor_equals_the_slow_reference() -> None:
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-100, 100, (3000, 2)), rng.uniform(-2, 15, 3000)].astype(np.float32)
    pts[:5, :2] = [[0, 0], [1e-3, -1e-9], [-5, 0], [0, -7], [79.9, 0]]  # the origin and axis-aligned points
    for cfg in (CFG, ScanContextConfig(n_rings=7, n_sectors=13, max_range_m=50.0, ground_offset_m=1.7)):
        got = scan_context(pts, cfg)
        assert got.shape == (cfg.n_rings, cfg.n_sectors) and got.dtype == np.float32
        np.testing.assert_array_equal(got, reference_descriptor(pts, cfg))
    assert np.count_nonzero(scan_context(pts, CFG)) > 500  # the test compared full descriptors, not zeros


def test_shift_distances_equal_the_slow_reference() -> None:
    rng = np.random.default_rng(2)
    q = rng.uniform(-0.5, 10, (CFG.n_rings, CFG.n_sectors)) * (rng.random((CFG.n_rings, CFG.n_sectors)) < 0.5)
    q[:, 3:9] = 0.0  # empty sectors: skipped in the mean
    cands = rng.uniform(-0.5, 10, (4, CFG.n_rings, CFG.n_sectors)) * (rng.random((4, CFG.n_rings, 1)) < 0.6)
    cands[1, :, 20:50] = 0.0
    cands[3] = 0.0  # nothing in common: distance 1
    got = shift_distances(q, cands)
    np.testing.assert_allclose(got, reference_distances(q, cands), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got[3], 1.0)
    assert np.min(shift_distances(q, q[None])) == pytest.approx(0.0, abs=1e-12)


def test_ring_keys() -> None:
    d = np.zeros((3, 4), np.float32)
    d[0, :2] = [2.0, -1.0]
    d[2] = 1.0
    np.testing.assert_allclose(ring_key(d, "occupancy"), [0.5, 0.0, 1.0])
    np.testing.assert_allclose(ring_key(d, "mean"), [0.25, 0.0, 1.0])
    with pytest.raises(ScanContextError, match="mode"):
        ring_key(d, "median")


@pytest.mark.parametrize("shift", [1, 7, 30, -13, 59])
def test_a_scan_turned_by_whole_sectors_is_the_column_shifted_descriptor(shift: int) -> None:
    rng = np.random.default_rng(3)
    n = 4000  # points well inside their bins, so turning by whole sectors moves none across a bin border
    ring_w = CFG.max_range_m / CFG.n_rings
    r = (rng.integers(0, CFG.n_rings, n) + rng.uniform(0.2, 0.8, n)) * ring_w
    az = (rng.integers(0, CFG.n_sectors, n) + rng.uniform(0.2, 0.8, n)) * SECTOR
    pts = np.c_[r * np.cos(az), r * np.sin(az), rng.uniform(-1, 12, n)]
    desc = scan_context(pts, CFG)
    turned = scan_context(rotate_scan(pts, shift * SECTOR), CFG)
    np.testing.assert_array_equal(turned, np.roll(desc, -shift, axis=1))  # column j of the turned = j + shift
    dist = shift_distances(turned, desc[None])[0]
    assert int(np.argmin(dist)) == shift % CFG.n_sectors and dist.min() == pytest.approx(0.0, abs=1e-12)


def test_the_matcher_recovers_any_yaw_to_within_a_sector() -> None:
    rng = np.random.default_rng(4)
    world = world_points(rng)
    places = [pose(x, y, yaw) for x, y, yaw in rng.uniform([-60, -60, -np.pi], [60, 60, np.pi], (12, 3))]
    db = ScanContextDb()
    for T in places:
        db.add(observe(world, T, rng), T)
    db.build()
    yaw_errors = []
    for k, psi in enumerate(np.radians([0.0, 3.0, 37.3, -91.7, 179.0, -150.2, 123.4])):
        i = k % len(places)
        T_true = places[i] @ yaw_transform(psi)  # the same spot, turned by psi
        m = db.query(observe(world, T_true, rng))
        assert m.db_index == i
        err = float(wrap_angle(matrix_to_euler(m.T_map_base[:3, :3])[2] - matrix_to_euler(T_true[:3, :3])[2]))
        yaw_errors.append(abs(err))
        np.testing.assert_allclose(m.T_map_base[:3, 3], places[i][:3, 3])  # the retrieved frame's position
    assert max(yaw_errors) <= SECTOR, np.degrees(yaw_errors)
    assert len(db.query_ms) == 7 and all(t > 0 for t in db.query_ms)


def test_a_query_near_a_database_pose_retrieves_it() -> None:
    rng = np.random.default_rng(5)
    world = world_points(rng)
    # a drive along a winding road, a database scan every 4 m
    s = np.arange(0.0, 160.0, 4.0)
    xy = np.c_[s - 80.0, 25.0 * np.sin(s / 30.0)]
    heading = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
    db = ScanContextDb()
    for (x, y), h in zip(xy, heading, strict=True):
        db.add(observe(world, pose(x, y, h), rng), pose(x, y, h))
    db.build()
    assert len(db) == len(s)
    hits, errors = 0, []
    for i in range(2, len(s) - 2, 3):
        off = rng.normal(0, 0.5, 2)  # another session: ~0.7 m off the database pose, turned up to ±30°
        T_q = pose(xy[i, 0] + off[0], xy[i, 1] + off[1], heading[i] + rng.uniform(-0.5, 0.5))
        m = db.query(observe(world, T_q, rng, keep=0.6))
        hits += m.db_index == i
        errors.append(np.linalg.norm(m.T_map_base[:2, 3] - T_q[:2, 3]))
    assert hits == len(range(2, len(s) - 2, 3)), (hits, errors)
    assert max(errors) < 2.5


def test_database_errors_and_travel_subsampling() -> None:
    db = ScanContextDb()
    with pytest.raises(ScanContextError, match="empty"):
        db.build()
    with pytest.raises(ScanContextError, match="build"):
        db.query(np.zeros((10, 3), np.float32))
    with pytest.raises(ScanContextError, match=r"\(4, 4\)"):
        db.add(np.zeros((10, 3), np.float32), np.eye(3))
    with pytest.raises(ScanContextError, match=r"\(N, 3\)"):
        scan_context(np.zeros(10), CFG)
    # standing still, then 0.3 m steps: a scan per metre driven
    p = np.c_[np.r_[np.zeros(5), 0.3 * np.arange(1, 11)], np.zeros(15), np.zeros(15)]
    np.testing.assert_array_equal(travel_subsample(p, 1.0), [0, 8, 12])
    assert travel_subsample(np.zeros((0, 3)), 1.0).shape == (0,)
