"""The BEV renderer and accumulator (services.bev): the renderer against a slow obvious reference (exact),
the incremental window against rendering from scratch (float32 bound), resets, config presets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from common.errors import HylocError
from common.geometry import euler_to_matrix, make_transform
from services.bev.config import BevConfig, Preset
from services.bev.core import BevAccumulator, StaleScanError, crop_scan, render_bev, render_window

STEP_NS = 100_000_000  # 10 Hz


def slow_render(points: np.ndarray, cfg: BevConfig) -> np.ndarray:
    """DESIGN §7 bev written out point by point in plain Python floats (IEEE float64)."""
    n = round(cfg.size_m / cfg.resolution_m)
    img = np.zeros((n, n), np.uint8)
    half, inv = cfg.size_m / 2, 1.0 / cfg.resolution_m
    for x, y, z in np.asarray(points, np.float32).astype(np.float64).tolist():
        if not (cfg.z_min_m <= z <= cfg.z_max_m):
            continue
        fr, fc = (half - x) * inv, (half - y) * inv  # rows along -x, columns along -y
        if not (0 <= fr < n and 0 <= fc < n):
            continue
        level = min(255, 1 + math.floor((z - cfg.z_min_m) * 254.0 / (cfg.z_max_m - cfg.z_min_m)))
        r, c = math.floor(fr), math.floor(fc)
        img[r, c] = max(img[r, c], level)
    return img


def random_points(rng: np.random.Generator, n: int, cfg: BevConfig, edges: bool = True) -> np.ndarray:
    """Points inside and outside the window, some non-finite and (edges) a fifth exactly on pixel and
    level edges."""
    pts = rng.uniform(-0.6 * cfg.size_m, 0.6 * cfg.size_m, (n, 3))
    pts[:, 2] = rng.uniform(cfg.z_min_m - 1, cfg.z_max_m + 1, n)
    m = n // 10 if edges else 0
    pts[:m, :2] = rng.integers(-2 * cfg.pixels, 2 * cfg.pixels, (m, 2)) * (cfg.resolution_m / 4)
    pts[m:2 * m, 2] = rng.choice([cfg.z_min_m, cfg.z_max_m, cfg.z_min_m + (cfg.z_max_m - cfg.z_min_m) / 254], m)
    if n >= 100:
        pts[2 * m:2 * m + 5] = [[np.nan, 0, 0], [0, np.inf, 0], [0, 0, np.nan], [1, 1, -np.inf], [-np.inf, 0, 1]]
    return pts.astype(np.float32)


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_render_equals_the_slow_reference_exactly(preset: Preset) -> None:
    cfg = BevConfig(preset=preset)
    rng = np.random.default_rng(1)
    for n in (0, 1, 5000, 20000):
        pts = random_points(rng, n, cfg) if n > 1 else np.full((n, 3), 1.0, np.float32)
        got = render_bev(pts, cfg)
        assert got.dtype == np.uint8 and got.shape == (cfg.pixels, cfg.pixels)
        np.testing.assert_array_equal(got, slow_render(pts, cfg))
    assert np.count_nonzero(got) > 1000 and got.max() == 255 and got[got > 0].min() == 1


def test_render_geometry_and_scaling() -> None:
    cfg = BevConfig(size_m=10.0, resolution_m=1.0, z_min_m=0.0, z_max_m=10.0)
    pts = np.array([[4.5, 0.5, 0.0],     # ahead, just left of the centre line: top row, column 4
                    [-4.5, -4.5, 10.0],  # behind-right: bottom-right corner, level 255
                    [0.5, 0.5, 5.0],     # the centre's upper-left pixel, level 128
                    [0.5, 0.5, 1.0],     # lower in the same column: the highest point wins
                    [5.0, 0.0, 1.0],     # on the top edge of the window: row 0 (inside)
                    [-5.0, 0.0, 1.0]],   # on the bottom edge: row floor(10) = 10 (outside)
                   np.float32)
    img = render_bev(pts, cfg)
    assert img[0, 4] == 1 and img[9, 9] == 255 and img[4, 4] == 1 + math.floor(5.0 * 25.4)
    assert img[0, 5] == 1 + math.floor(25.4)  # x = 5: (5 - 5) * 1 = row 0
    assert np.count_nonzero(img) == 4
    with pytest.raises(HylocError, match=r"\(N, 3\)"):
        render_bev(np.zeros((4, 2), np.float32), cfg)


def test_crop_keeps_the_horizontal_range_window_in_order() -> None:
    cfg = BevConfig(min_range_m=1.0, max_range_m=30.0)
    pts = np.array([[0.5, 0.5, 9.0], [1.0, 0.0, 0.0], [30.0, 0.0, 50.0], [21.3, 21.3, 0.0], [3, 4, np.nan],
                    [np.nan, 2, 0], [-5, 5, -1]], np.float32)
    np.testing.assert_array_equal(crop_scan(pts, cfg), pts[[1, 2, 6]])


def test_presets_and_validation() -> None:
    assert BevConfig().pixels == 200 and BevConfig(preset="paper").pixels == 400
    p = BevConfig.from_preset("paper", k=5)
    assert (p.size_m, p.resolution_m, p.k) == (100.0, 0.25, 5)
    assert BevConfig(preset="paper", resolution_m=0.5).pixels == 200  # explicit values win
    with pytest.raises(ValidationError, match="z_max_m"):
        BevConfig(z_min_m=3.0, z_max_m=1.0)
    with pytest.raises(ValidationError, match="whole number of pixels"):
        BevConfig(size_m=100.0, resolution_m=0.3)


def motion(rng: np.random.Generator, scale: float) -> np.ndarray:
    """A plausible step between scans: mostly forward, some yaw, a little roll/pitch and z."""
    return make_transform(euler_to_matrix(*rng.normal(0, [0.01 * scale, 0.01 * scale, 0.08 * scale])),
                          rng.normal(0, [0.8 * scale, 0.2 * scale, 0.03 * scale]))


def near_edge_pixels(points: np.ndarray, cfg: BevConfig, eps_m: float = 1e-4) -> set[tuple[int, int]]:
    """Pixels (and their 8 neighbours) holding a point within eps_m of a place where rounding can change the
    render: a pixel edge (the image border included), a height-level edge, or the z window's ends."""
    half, res = 0.5 * cfg.size_m, cfg.resolution_m
    fr, fc = (half - points[:, 0]) / res, (half - points[:, 1]) / res
    zscale = 254.0 / (cfg.z_max_m - cfg.z_min_m)
    fz = (points[:, 2] - cfg.z_min_m) * zscale
    e = eps_m / res

    def near(f: np.ndarray, tol: float) -> np.ndarray:
        return np.abs(f - np.round(f)) < tol

    hit = near(fr, e) | near(fc, e) | near(fz, eps_m * zscale)
    hit |= (np.abs(points[:, 2] - cfg.z_min_m) < eps_m) | (np.abs(points[:, 2] - cfg.z_max_m) < eps_m)
    out = set()
    for r, c in zip(np.floor(fr[hit]).astype(int), np.floor(fc[hit]).astype(int), strict=True):
        out.update((r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1))
    return out


def assert_close_images(got: np.ndarray, want: np.ndarray, window_points: np.ndarray, cfg: BevConfig) -> None:
    """The incremental window against a from-scratch render of window_points (float64, current base_link).

    The window is moved step by step and stored as float32, so a point ends up within ~1e-5 m (float32
    rounding at 60 m, over k steps) of where one float64 transform puts it. So a pixel may differ only where
    such a point lies within 1e-4 m of a pixel edge, a level edge or the z window's ends (near_edge_pixels);
    everywhere else the images are identical."""
    bad = {(int(r), int(c)) for r, c in np.argwhere(got != want)}
    unexplained = bad - near_edge_pixels(window_points, cfg)
    assert not unexplained, [(rc, int(got[rc]), int(want[rc])) for rc in sorted(unexplained)[:5]]


def moved_points(scans: list[np.ndarray], poses: list[np.ndarray], T_cur: np.ndarray) -> np.ndarray:
    """Every scan's points in the current base_link by one float64 transform each (the slow reference)."""
    inv = np.linalg.inv(T_cur)
    return np.concatenate([p.astype(np.float64) @ (inv @ T)[:3, :3].T + (inv @ T)[:3, 3]
                           for p, T in zip(scans, poses, strict=True)])


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31), k=st.integers(1, 10), n_scans=st.integers(1, 16),
       preset=st.sampled_from(["small", "paper"]), scale=st.floats(0.0, 1.5))
def test_incremental_window_equals_rendering_from_scratch(seed: int, k: int, n_scans: int, preset: Preset,
                                                          scale: float) -> None:
    rng = np.random.default_rng(seed)
    cfg = BevConfig(preset=preset, k=k)
    acc = BevAccumulator(cfg)
    scans: list[np.ndarray] = []
    poses: list[np.ndarray] = []
    T = make_transform(euler_to_matrix(0, 0, rng.uniform(-np.pi, np.pi)), rng.uniform(-500, 500, 3))
    for i in range(n_scans):
        T = T @ motion(rng, scale)
        # no points placed exactly on edges here: any float rounding moves those (see assert_close_images)
        pts = random_points(rng, int(rng.integers(500, 8000)), cfg, edges=False)
        res = acc.update(10**18 + i * STEP_NS, pts, T)
        scans.append(crop_scan(pts, cfg))
        poses.append(T)
        assert not res.window_reset and res.n_scans == min(i + 1, k) and res.source_stamp_ns == 10**18 + i * STEP_NS
        assert_close_images(res.image, render_window(scans[-k:], poses[-k:], T, cfg),
                            moved_points(scans[-k:], poses[-k:], T), cfg)
    stored, _ = acc.window()
    assert len(stored) == min(n_scans, k)


def test_window_is_expressed_in_the_current_base_link() -> None:
    """A fixed landmark seen once stays where the robot's motion says it is."""
    cfg = BevConfig(size_m=20.0, resolution_m=0.5, k=3, min_range_m=0.0)
    acc = BevAccumulator(cfg)
    acc.update(0, np.array([[5.2, 0.1, 1.0]], np.float32), np.eye(4))  # 5.2 m ahead, 0.1 m left
    # the robot drives 2 m forward and turns left 90°: the landmark is now 3.2 m to its right (−y)
    T1 = make_transform(euler_to_matrix(0, 0, np.pi / 2), np.array([2.0, 0.0, 0.0]))
    res = acc.update(STEP_NS, np.zeros((0, 3), np.float32), T1)
    assert res.n_scans == 2
    np.testing.assert_array_equal(np.argwhere(res.image), [[19, 26]])  # row (10 − 0.1)/0.5, col (10 + 3.2)/0.5
    np.testing.assert_allclose(acc.window()[0][0], [[0.1, -3.2, 1.0]], atol=1e-6)


def test_gap_jump_backwards_and_nonfinite_reset_the_window() -> None:
    cfg = BevConfig(k=4, max_gap_s=0.5, max_jump_m=2.0)
    acc = BevAccumulator(cfg)
    rng = np.random.default_rng(3)
    pts = random_points(rng, 2000, cfg)
    t, T = 0, np.eye(4)

    def step(dt_ns: int, dx: float) -> tuple[bool, str, int]:
        nonlocal t, T
        t += dt_ns
        T = T @ make_transform(np.eye(3), np.array([dx, 0.0, 0.0]))
        r = acc.update(t, pts, T)
        if r.window_reset:  # the image holds the new scan alone
            np.testing.assert_array_equal(r.image, render_bev(crop_scan(pts, cfg), cfg))
        return r.window_reset, r.reset_reason, r.n_scans

    assert step(0, 0.0) == (False, "", 1)  # the first scan starts a window: not a reset
    assert [step(STEP_NS, 0.5)[2] for _ in range(5)] == [2, 3, 4, 4, 4]
    reset, why, n = step(600_000_000, 0.5)
    assert reset and n == 1 and "gap of 0.600 s" in why and "max_gap_s 0.5" in why
    assert step(STEP_NS, 0.5)[2] == 2
    reset, why, n = step(STEP_NS, 2.5)
    assert reset and n == 1 and "jump of 2.50 m" in why
    with pytest.raises(StaleScanError, match="duplicate"):  # the same stamp again: rejected, window kept
        step(0, 0.1)
    t += STEP_NS
    r = acc.update(t, pts, np.full((4, 4), np.nan))
    assert r.window_reset and r.n_scans == 1 and "non-finite" in r.reset_reason
    r = acc.update(t + STEP_NS, pts, np.eye(4))  # relative to a non-finite pose: reset again
    assert r.window_reset and "non-finite" in r.reset_reason
    assert acc.update(t + 2 * STEP_NS, pts, np.eye(4)).n_scans == 2 and acc.resets == 4


def test_capacity_grows_and_empty_scans_count() -> None:
    cfg = BevConfig(k=3)
    acc = BevAccumulator(cfg, capacity=10)
    rng = np.random.default_rng(4)
    scans = [random_points(rng, n, cfg) for n in (5, 3000, 0, 7000)]
    for i, pts in enumerate(scans):
        res = acc.update(i * STEP_NS, pts, np.eye(4))
    assert res.n_scans == 3
    want = render_bev(np.concatenate([crop_scan(s, cfg) for s in scans[1:]]), cfg)
    np.testing.assert_array_equal(res.image, want)
    with pytest.raises(HylocError, match="T_odom_base of shape"):
        acc.update(10 * STEP_NS, scans[0], np.eye(3))
