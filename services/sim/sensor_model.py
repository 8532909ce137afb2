"""What the HDL-32E makes of each ray's first hit: loss, range noise, intensity, body-frame point.

Per ray (R = B scans x K rays), given the hit distance t along the unit direction, the hit
triangle and its normal, and pre-drawn random numbers:
- lost: no hit, t outside [min, max] range; randomly (`dropout`); at grazing incidence
  (|cos| < 0.17 fades to nothing at 0.02); with range: P = 1 / (1 + (t / r_eff)^8), r_eff =
  max_range (0.45 + 0.55 sqrt(reflectivity / 160)) so dark surfaces fade first;
- below the terrain (a guard for parts sunk into the ground; ground hits are exempt);
- range r = t + N(0, sigma); inside a crown r grows by an exponential depth (capped at 1.5 m);
- intensity = reflectivity (0.35 + 0.65 |cos|) exp(N(0, s)), rounded, in 1..255; ground hits take
  their reflectivity from the ground raster at the hit;
- point = d_body r + t_body_sensor, dropped unless every coordinate is inside the fixed-point
  range -100 ... +227.675 m (with half a step of margin).

Two implementations with one contract: `sensor_model_reference` (numpy, float64, obvious) and
`sensor_model` (a fused numba loop, the one used); tests hold them equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from services.sim.config import LidarConfig
from services.sim.meshes import Kind

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
FIXED_MIN_M, FIXED_MAX_M = -100.0, -100.0 + 65535 * 0.005
_MARGIN = 0.0025
_GROUND = int(Kind.GROUND)
_CANOPY = int(Kind.CANOPY)


@dataclass
class SceneArrays:
    """Per-triangle attributes and the rasters the model reads. An empty raster (0, 0) = none."""

    kind: NDArray[np.uint8]
    reflect: NDArray[np.uint8]
    ground_reflect: NDArray[np.uint8]
    ground_origin: tuple[float, float, float]  # x0, y0, res
    terrain_heights: F64
    terrain_origin: tuple[float, float, float]


@dataclass
class RayHits:
    """Inputs per ray: t (R,) f32, prim (R,) i64 (-1 miss), normal (R, 3) f32, dirs (R, 3) f32 map
    frame, d_body (R, 3) f32 NCLT body frame, o_scan (B, 3) f32 sensor origins (ray i is scan i // K),
    K rays per scan, and the random numbers u_drop, u_depth (uniform), n_range, n_int (normal), (R,)."""

    t: F32
    prim: NDArray[np.int64]
    normal: F32
    dirs: F32
    d_body: F32
    o_scan: F32
    K: int
    u_drop: F32
    u_depth: F32
    n_range: F32
    n_int: F32


def sensor_model_reference(h: RayHits, sa: SceneArrays, cfg: LidarConfig, t_body_sensor: F64
                           ) -> tuple[NDArray[np.bool_], F64, NDArray[np.uint8], NDArray[np.uint8]]:
    """(keep (R,), points_body_ned (R, 3) f64, intensity (R,) u1, kind (R,) u1) - numpy float64."""
    R = len(h.t)
    t = h.t.astype(np.float64)
    keep = (h.prim >= 0) & (t >= cfg.min_range_m) & (t <= cfg.max_range_m)
    prim = np.where(h.prim >= 0, h.prim, 0)
    kind = sa.kind[prim].copy()
    scan = np.arange(R) // h.K
    world = h.o_scan[scan].astype(np.float64) + h.dirs.astype(np.float64) * t[:, None]
    world[~keep] = 0.0
    refl = sa.reflect[prim].astype(np.float64)
    if sa.ground_reflect.size:
        x0, y0, res = sa.ground_origin
        nx, ny = sa.ground_reflect.shape
        g = kind == _GROUND
        i = np.clip(((world[g, 0] - x0) / res).astype(np.int64), 0, nx - 1)
        j = np.clip(((world[g, 1] - y0) / res).astype(np.int64), 0, ny - 1)
        refl[g] = sa.ground_reflect[i, j]
    cos_inc = np.abs(np.sum(h.normal.astype(np.float64) * h.dirs.astype(np.float64), axis=1))
    r_eff = cfg.max_range_m * (0.45 + 0.55 * np.sqrt(refl / 160.0))
    p_ret = (1.0 - cfg.dropout) * np.clip((cos_inc - 0.02) / 0.15, 0.0, 1.0) / (1.0 + (t / r_eff) ** 8)
    keep &= h.u_drop.astype(np.float64) < p_ret
    if sa.terrain_heights.size:
        x0, y0, res = sa.terrain_origin
        H = sa.terrain_heights
        fx = np.clip((world[:, 0] - x0) / res, 0, H.shape[0] - 1.000001)
        fy = np.clip((world[:, 1] - y0) / res, 0, H.shape[1] - 1.000001)
        i, j = fx.astype(np.int64), fy.astype(np.int64)
        u, v = fx - i, fy - j
        zg = ((1 - u) * (1 - v) * H[i, j] + u * (1 - v) * H[i + 1, j]
              + (1 - u) * v * H[i, j + 1] + u * v * H[i + 1, j + 1])
        keep &= (kind == _GROUND) | (world[:, 2] >= zg - 0.25)
    r = t + cfg.range_noise_m * h.n_range.astype(np.float64)
    if cfg.foliage_depth_m > 0:
        c = kind == _CANOPY
        depth = -np.log(np.maximum(h.u_depth[c].astype(np.float64), 1e-6)) * cfg.foliage_depth_m
        r[c] += np.minimum(depth, 1.5)
    keep &= (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
    inten = refl * (0.35 + 0.65 * cos_inc) * np.exp(cfg.intensity_noise * h.n_int.astype(np.float64))
    inten = np.clip(np.rint(inten), 1, 255).astype(np.uint8)
    pts = h.d_body.astype(np.float64) * r[:, None] + t_body_sensor
    keep &= np.all((pts > FIXED_MIN_M + _MARGIN) & (pts < FIXED_MAX_M - _MARGIN), axis=1)
    return keep, pts, inten, kind


@numba.njit(cache=True)
def _kernel(t, prim, normal, dirs, d_body, o_scan, K, u_drop, u_depth, n_range, n_int,
            mkind, mreflect, graster, gx0, gy0, gres, theights, tx0, ty0, tres,
            min_r, max_r, noise, dropout, inoise, fdepth, tbs, keep, pts, inten, kind):  # pragma: no cover
    R = t.shape[0]
    gnx, gny = graster.shape
    tnx, tny = theights.shape
    for n in range(R):
        keep[n] = False
        pr = prim[n]
        if pr < 0:
            kind[n] = 0
            inten[n] = 0
            continue
        k = mkind[pr]
        kind[n] = k
        th = np.float64(t[n])
        if th < min_r or th > max_r:
            inten[n] = 0
            continue
        s = n // K
        dx, dy, dz = np.float64(dirs[n, 0]), np.float64(dirs[n, 1]), np.float64(dirs[n, 2])
        wx = np.float64(o_scan[s, 0]) + dx * th
        wy = np.float64(o_scan[s, 1]) + dy * th
        wz = np.float64(o_scan[s, 2]) + dz * th
        refl = np.float64(mreflect[pr])
        if k == _GROUND and gnx > 0:
            i = int((wx - gx0) / gres)
            j = int((wy - gy0) / gres)
            i = min(max(i, 0), gnx - 1)
            j = min(max(j, 0), gny - 1)
            refl = np.float64(graster[i, j])
        c = abs(np.float64(normal[n, 0]) * dx + np.float64(normal[n, 1]) * dy + np.float64(normal[n, 2]) * dz)
        r_eff = max_r * (0.45 + 0.55 * np.sqrt(refl / 160.0))
        q = th / r_eff
        q2 = q * q
        q4 = q2 * q2
        inc = min(max((c - 0.02) / 0.15, 0.0), 1.0)
        p = (1.0 - dropout) * inc / (1.0 + q4 * q4)
        inten[n] = np.uint8(min(max(np.rint(refl * (0.35 + 0.65 * c) * np.exp(inoise * np.float64(n_int[n]))),
                                    1.0), 255.0))
        if not np.float64(u_drop[n]) < p:
            continue
        if tnx > 0 and k != _GROUND:
            fx = min(max((wx - tx0) / tres, 0.0), tnx - 1.000001)
            fy = min(max((wy - ty0) / tres, 0.0), tny - 1.000001)
            i = int(fx)
            j = int(fy)
            u = fx - i
            v = fy - j
            zg = ((1 - u) * (1 - v) * theights[i, j] + u * (1 - v) * theights[i + 1, j]
                  + (1 - u) * v * theights[i, j + 1] + u * v * theights[i + 1, j + 1])
            if wz < zg - 0.25:
                continue
        r = th + noise * np.float64(n_range[n])
        if k == _CANOPY and fdepth > 0:
            r += min(-np.log(max(np.float64(u_depth[n]), 1e-6)) * fdepth, 1.5)
        if r < min_r or r > max_r:
            continue
        ok = True
        for a in range(3):
            v_ = np.float64(d_body[n, a]) * r + tbs[a]
            pts[n, a] = v_
            if not (v_ > FIXED_MIN_M + _MARGIN and v_ < FIXED_MAX_M - _MARGIN):
                ok = False
        keep[n] = ok


def sensor_model(h: RayHits, sa: SceneArrays, cfg: LidarConfig, t_body_sensor: F64
                 ) -> tuple[NDArray[np.bool_], F64, NDArray[np.uint8], NDArray[np.uint8]]:
    """Same contract as `sensor_model_reference`, one fused pass (numba). Points of rays not kept
    are undefined."""
    R = len(h.t)
    keep = np.empty(R, np.bool_)
    pts = np.empty((R, 3), np.float64)
    inten = np.empty(R, np.uint8)
    kind = np.empty(R, np.uint8)
    gx0, gy0, gres = sa.ground_origin
    tx0, ty0, tres = sa.terrain_origin
    _kernel(h.t, h.prim, h.normal, h.dirs, h.d_body, h.o_scan, h.K, h.u_drop, h.u_depth, h.n_range, h.n_int,
            sa.kind, sa.reflect, sa.ground_reflect, gx0, gy0, gres, sa.terrain_heights, tx0, ty0, tres,
            float(cfg.min_range_m), float(cfg.max_range_m), float(cfg.range_noise_m), float(cfg.dropout),
            float(cfg.intensity_noise), float(cfg.foliage_depth_m), np.ascontiguousarray(t_body_sensor, np.float64),
            keep, pts, inten, kind)
    return keep, pts, inten, kind
