"""The BEV renderer (DESIGN §7 bev): points in base_link -> (H, W) u8 height image. The one definition,
used by the node (through BevAccumulator) and by the GP's training.

Geometry: the window is size_m × size_m centred on the robot; row = floor((size_m/2 − x) / res) (forward is
up), col = floor((size_m/2 − y) / res) (left is left), both computed in float64 as `(half − v) * (1/res)`.
A pixel holds the highest point of its column with z_min_m <= z <= z_max_m as
level = min(255, 1 + floor((z − z_min_m) · 254 / (z_max_m − z_min_m))), 0 where no point falls.

Kernels are numba, one pass, max per pixel, not fastmath: the same float64 arithmetic as the numpy
reference in the tests, so they agree exactly. The accumulator's window is stored as coordinate rows
(structure of arrays): moving it then vectorises, and moving and rendering in two passes measured twice
as fast as one fused pass over (N, 3) points (bench/gp.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from common.errors import HylocError
from common.geometry import invert_transform
from services.bev.config import BevConfig

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


@dataclass(frozen=True)
class Grid:
    """The renderer's constants (float64) derived once from a BevConfig."""

    half_m: float
    inv_res: float
    pixels: int
    z_min_m: float
    z_max_m: float
    z_scale: float  # levels per metre: 254 / (z_max − z_min)
    r2_min: float  # squared horizontal range bounds of the per-scan crop (m²)
    r2_max: float

    @staticmethod
    def of(cfg: BevConfig) -> Grid:
        return Grid(half_m=0.5 * cfg.size_m, inv_res=1.0 / cfg.resolution_m, pixels=cfg.pixels,
                    z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m, z_scale=254.0 / (cfg.z_max_m - cfg.z_min_m),
                    r2_min=cfg.min_range_m ** 2, r2_max=cfg.max_range_m ** 2)


@nb.njit(cache=True, inline="always")
def splat(x: float, y: float, z: float, half: float, inv: float, n: int, zmin: float, zmax: float,
           zscale: float, image: np.ndarray) -> None:  # pragma: no cover (numba)
    # comparisons written so that NaN fails them: a non-finite point is never drawn
    if not (z >= zmin and z <= zmax):
        return
    fr = (half - x) * inv
    fc = (half - y) * inv
    if not (fr >= 0.0 and fr < n and fc >= 0.0 and fc < n):
        return
    level = 1 + int((z - zmin) * zscale)
    if level > 255:
        level = 255
    r = int(fr)
    c = int(fc)
    if level > image[r, c]:
        image[r, c] = level


@nb.njit(cache=True)
def _render_kernel(points: np.ndarray, half: float, inv: float, n: int, zmin: float, zmax: float,
                   zscale: float, image: np.ndarray) -> None:  # pragma: no cover (numba)
    for i in range(points.shape[0]):
        splat(np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2]),
               half, inv, n, zmin, zmax, zscale, image)


@nb.njit(cache=True)
def crop_kernel(points: np.ndarray, r2_min: float, r2_max: float, xs: np.ndarray, ys: np.ndarray,
                 zs: np.ndarray) -> int:  # pragma: no cover (numba)
    """Copy the kept points of an (N, 3) scan into the coordinate rows xs, ys, zs; returns how many."""
    m = 0
    for i in range(points.shape[0]):
        x = np.float64(points[i, 0])
        y = np.float64(points[i, 1])
        z = np.float64(points[i, 2])
        r2 = x * x + y * y
        if r2 >= r2_min and r2 <= r2_max and np.isfinite(z):
            xs[m] = points[i, 0]
            ys[m] = points[i, 1]
            zs[m] = points[i, 2]
            m += 1
    return m


@nb.njit(cache=True)
def move_kernel(X: np.ndarray, Y: np.ndarray, Z: np.ndarray, counts: np.ndarray, keep_slot: int, R: np.ndarray,
                 t: np.ndarray) -> None:  # pragma: no cover (numba)
    """Re-express every slot but `keep_slot` by (R, t), in place: float64 arithmetic, stored as float32.
    Coordinates in separate rows (structure of arrays) and no branch in the inner loop, so it vectorises."""
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    for s in range(X.shape[0]):
        if s == keep_slot:
            continue
        xs, ys, zs = X[s], Y[s], Z[s]
        for i in range(counts[s]):
            x = np.float64(xs[i])
            y = np.float64(ys[i])
            z = np.float64(zs[i])
            xs[i] = np.float32(r00 * x + r01 * y + r02 * z + t0)
            ys[i] = np.float32(r10 * x + r11 * y + r12 * z + t1)
            zs[i] = np.float32(r20 * x + r21 * y + r22 * z + t2)


@nb.njit(cache=True)
def render_slots_kernel(X: np.ndarray, Y: np.ndarray, Z: np.ndarray, counts: np.ndarray, half: float, inv: float,
                         n: int, zmin: float, zmax: float, zscale: float,
                         image: np.ndarray) -> None:  # pragma: no cover (numba)
    for s in range(X.shape[0]):
        xs, ys, zs = X[s], Y[s], Z[s]
        for i in range(counts[s]):
            splat(np.float64(xs[i]), np.float64(ys[i]), np.float64(zs[i]), half, inv, n, zmin, zmax, zscale, image)


def check_points(points: np.ndarray, where: str) -> F32:
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] != 3:
        raise HylocError(f"{where}: expected points of shape (N, 3), found {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)


def render_bev(points_base: np.ndarray, cfg: BevConfig) -> U8:
    """Points (N, 3) float32 metres in base_link -> the (H, W) uint8 height image (see the module doc).

    Only the z window and the image bounds apply here; the per-scan range crop (`crop_scan`) is the
    caller's (the accumulator crops each scan once, in its own frame)."""
    g = Grid.of(cfg)
    image = np.zeros((g.pixels, g.pixels), np.uint8)
    _render_kernel(check_points(points_base, "render_bev"), g.half_m, g.inv_res, g.pixels, g.z_min_m,
                   g.z_max_m, g.z_scale, image)
    return image


def crop_scan(points_base: np.ndarray, cfg: BevConfig) -> F32:
    """The points (N, 3) of one scan, in its own base_link, kept for the window: horizontal range in
    [min_range_m, max_range_m] and finite. Returns a new (M, 3) float32 array, order kept."""
    pts = check_points(points_base, "crop_scan")
    g = Grid.of(cfg)
    out = np.empty((3, pts.shape[0]), np.float32)
    m = crop_kernel(pts, g.r2_min, g.r2_max, out[0], out[1], out[2])
    return np.ascontiguousarray(out[:, :m].T)


def render_window(scans_base: list[np.ndarray], T_odom_base: list[np.ndarray], T_odom_base_cur: np.ndarray,
                  cfg: BevConfig) -> U8:
    """From scratch: cropped scans (each (N_i, 3) f4 in its own base_link, from `crop_scan`) taken at
    T_odom_base[i] (4, 4), each moved into the current base_link by T_base_cur⁻¹·T_odom_base_i, then
    rendered. The reference for the accumulator, and the way training renders a random frame."""
    if len(scans_base) != len(T_odom_base):
        raise HylocError(f"render_window: {len(scans_base)} scans but {len(T_odom_base)} poses")
    T_cur_inv = invert_transform(T_odom_base_cur)
    moved = []
    for pts, T in zip(scans_base, T_odom_base, strict=True):
        T_rel = T_cur_inv @ np.asarray(T, np.float64)
        p = check_points(pts, "render_window").astype(np.float64)
        moved.append((p @ T_rel[:3, :3].T + T_rel[:3, 3]).astype(np.float32))
    return render_bev(np.concatenate(moved) if moved else np.zeros((0, 3), np.float32), cfg)
