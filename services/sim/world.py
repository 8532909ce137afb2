"""The simulated campus: a static backbone and what changes from session to session.

Static (the same in every session, what a map can rely on): terrain, buildings of varied
footprint (rectangles, L-, T- and U-shapes, tiers, roof plant), walls, mesh fences and hedges
along paths, lamp posts, signs, bollards, benches, tree trunks and main branches, conifers.
Per session (`session_mesh`): deciduous crowns by foliage (dense in summer, sparse twigs in
winter), parked cars (which slots are taken and by what car differs every session),
construction sites (fences, containers, piles, an excavator, barriers, cones) inside their
date windows, and the ground's reflectivity (snow on lawns, gravel on active sites).

Everything is in the REP-103 `map` frame: x North, y West, z up, metres; the paths' extent is
centred on the origin. Placement uses rasters at `RASTER_RES` over the terrain's extent:
distance to the nearest path edge (`clear`), occupied ground (`occ`, buildings/lots/sites with
a buffer), small objects (`objs`), and the ground class (`ground_class`).
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt, gaussian_filter

from services.sim.config import WorldConfig
from services.sim.containers import ContainerStacks
from services.sim.meshes import (
    Kind,
    Mesh,
    boxes,
    cones,
    ellipsoids,
    heightfield,
    icosphere_vertex_count,
    oriented_prisms,
    prisms,
)
from services.sim.routes import PathNetwork, generate_network
from services.sim.sessions import SessionSpec

F64 = NDArray[np.float64]
RASTER_RES = 0.5  # m per pixel of the placement and ground rasters


class Ground(IntEnum):
    GRASS = 0
    CONCRETE = 1
    ASPHALT = 2
    PAINT = 3
    GRAVEL = 4


#: ground class -> (mean reflectivity, texture amplitude) for bare ground; snow replaces GRASS.
GROUND_REFLECT = {Ground.GRASS: (55, 16), Ground.CONCRETE: (48, 8), Ground.ASPHALT: (14, 4),
                  Ground.PAINT: (165, 10), Ground.GRAVEL: (36, 12)}
SNOW_REFLECT = (112, 8)


# --------------------------------------------------------------------------- rasters, terrain


@dataclass
class Grid:
    """A raster frame: pixel (i, j) covers x0 + i res ... and y0 + j res ..., shape (nx, ny)."""

    x0: float
    y0: float
    res: float
    nx: int
    ny: int

    def index(self, xy: F64) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Pixel indices of points (n, 2), clipped to the raster."""
        i = np.clip(((xy[:, 0] - self.x0) / self.res).astype(np.int64), 0, self.nx - 1)
        j = np.clip(((xy[:, 1] - self.y0) / self.res).astype(np.int64), 0, self.ny - 1)
        return i, j

    def centres(self) -> tuple[F64, F64]:
        # float arange: the same values as the integer one, typed float64 for the checker
        i, j = np.arange(self.nx, dtype=np.float64), np.arange(self.ny, dtype=np.float64)
        return self.x0 + (i + 0.5) * self.res, self.y0 + (j + 0.5) * self.res

    def rect_pixels(self, centre: F64, yaw: float, half_l: float, half_w: float
                    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Pixels whose centres lie inside a rotated rectangle (clipped to the raster)."""
        c, s = np.cos(yaw), np.sin(yaw)
        ext = abs(half_l * c) + abs(half_w * s), abs(half_l * s) + abs(half_w * c)
        i0 = max(int((centre[0] - ext[0] - self.x0) / self.res), 0)
        i1 = min(int((centre[0] + ext[0] - self.x0) / self.res) + 1, self.nx)
        j0 = max(int((centre[1] - ext[1] - self.y0) / self.res), 0)
        j1 = min(int((centre[1] + ext[1] - self.y0) / self.res) + 1, self.ny)
        if i0 >= i1 or j0 >= j1:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
        px = self.x0 + (ii + 0.5) * self.res - centre[0]
        py = self.y0 + (jj + 0.5) * self.res - centre[1]
        u = c * px + s * py
        v = -s * px + c * py
        m = (np.abs(u) <= half_l) & (np.abs(v) <= half_w)
        return ii[m], jj[m]


@dataclass
class Terrain:
    """Smooth relief: a gentle plane plus Gaussian bumps; meshed on a grid of `res` metres."""

    slope: F64  # (2,) dz/dx, dz/dy
    bump_xy: F64  # (k, 2)
    bump_amp: F64  # (k,)
    bump_sigma: F64  # (k,)
    x0: float
    y0: float
    res: float
    heights: F64  # (nx, ny) grid of the mesh

    def _bumps(self, xy: F64) -> tuple[F64, F64, NDArray[np.int64]]:
        """Offsets (n, k', 2) to the bumps that matter for these points, their values (n, k') and
        indices (k',). A bump farther than 6 sigma from the points' bounding box adds < 2e-8 of
        its amplitude and is left out (queries come in spatially compact chunks)."""
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        gap = np.maximum(np.maximum(lo - self.bump_xy, self.bump_xy - hi), 0.0)
        near = np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) < 6.0 * self.bump_sigma)
        d = xy[:, None, :] - self.bump_xy[near][None]
        e = self.bump_amp[near] * np.exp(-np.sum(d * d, axis=2) / (2 * self.bump_sigma[near] ** 2))
        return d, e, near

    def height(self, xy: F64) -> F64:
        """Analytic height (n,) at points (n, 2) (the mesh interpolates it within millimetres)."""
        xy = np.atleast_2d(np.asarray(xy, float))
        h = xy @ self.slope
        for a in range(0, len(xy), 2048):
            h[a:a + 2048] += self._bumps(xy[a:a + 2048])[1].sum(axis=1)
        return h

    def gradient(self, xy: F64) -> F64:
        xy = np.atleast_2d(np.asarray(xy, float))
        g = np.broadcast_to(self.slope, xy.shape).copy()
        for a in range(0, len(xy), 2048):
            d, e, near = self._bumps(xy[a:a + 2048])
            g[a:a + 2048] -= np.einsum("nk,nkc->nc", e / self.bump_sigma[near] ** 2, d)
        return g

    def normal(self, xy: F64) -> F64:
        g = self.gradient(xy)
        n = np.concatenate([-g, np.ones((len(g), 1))], axis=1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def grid_height(self, xy: F64) -> F64:
        """Height of the terrain *mesh* at points (n, 2): bilinear in the grid (fast, for filters)."""
        fx = np.clip((xy[:, 0] - self.x0) / self.res, 0, self.heights.shape[0] - 1.000001)
        fy = np.clip((xy[:, 1] - self.y0) / self.res, 0, self.heights.shape[1] - 1.000001)
        i, j = fx.astype(np.int64), fy.astype(np.int64)
        u, v = fx - i, fy - j
        H = self.heights
        return ((1 - u) * (1 - v) * H[i, j] + u * (1 - v) * H[i + 1, j]
                + (1 - u) * v * H[i, j + 1] + u * v * H[i + 1, j + 1])

    def mesh(self) -> Mesh:
        return heightfield(self.x0, self.y0, self.res, self.heights)


# --------------------------------------------------------------------------- objects


@dataclass
class Trees:
    """n trees. Deciduous crowns are per-session (foliage); trunks, branches and conifers static."""

    xy: F64
    z0: F64
    trunk_r: F64
    crown_base: F64  # height of the crown's bottom above z0
    crown_r: F64
    crown_h: F64
    conifer: NDArray[np.bool_]
    lump: NDArray[np.float32]  # (n, V) radial scale of crown vertices
    branch_p0: F64  # (b, 3)
    branch_p1: F64
    branch_r: F64
    reflect: F64  # leaves

    def crown_centre(self) -> F64:
        return np.c_[self.xy, self.z0 + self.crown_base + 0.5 * self.crown_h]


@dataclass
class ConstructionSite:
    """A rectangle that is a lawn outside [start, end) (date ordinals) and a site inside it; its
    objects appear over the first part of the window (`parts`: (appear ordinal, mesh))."""

    centre: F64
    yaw: float
    size: F64  # (2,) length, depth
    start: int
    end: int
    parts: list[tuple[int, Mesh]] = field(default_factory=list)

    def active(self, ordinal: int) -> bool:
        return self.start <= ordinal < self.end


@dataclass
class World:
    """The generated campus (see module doc). `extent` = (x0, x1, y0, y1) of the path network."""

    config: WorldConfig
    seed: int
    extent: tuple[float, float, float, float]
    grid: Grid
    terrain: Terrain
    network: PathNetwork
    clear: NDArray[np.float32]  # distance to the nearest path edge (m), on `grid`
    ground_class: NDArray[np.uint8]
    ground_texture: NDArray[np.int8]
    static_mesh: Mesh
    trees: Trees
    parking_xy: F64  # (s, 2) slot centres
    parking_yaw: F64
    parking_z: F64
    lots: list[tuple[F64, float, F64]]  # (centre, yaw, (length, depth)) for pictures
    sites: list[ConstructionSite]
    buildings: list[tuple[F64, float, F64, float]]  # (centre, yaw, (length, width), height) boxes
    walls: list[tuple[F64, F64, int]]  # (p0, p1, Kind)
    poles_xy: F64
    containers: ContainerStacks | None = None  # a container yard's stacks (services/sim/yard.py)

    # ------------------------------------------------------------------ per session

    def ground_reflectivity(self, spec: SessionSpec) -> NDArray[np.uint8]:
        """(nx, ny) uint8 reflectivity of the ground on this date (snow, active sites)."""
        cls = self.ground_class.copy()
        for site in self.sites:
            if site.active(spec.ordinal):
                i, j = self.grid.rect_pixels(site.centre, site.yaw, site.size[0] / 2, site.size[1] / 2)
                cls[i, j] = Ground.GRAVEL
        base = np.zeros(len(Ground), np.float32)
        amp = np.zeros(len(Ground), np.float32)
        for g, (m, a) in GROUND_REFLECT.items():
            base[g], amp[g] = m, a
        if spec.snow:
            base[Ground.GRASS], amp[Ground.GRASS] = SNOW_REFLECT
        r = base[cls] + amp[cls] * (self.ground_texture.astype(np.float32) / 127.0)
        return np.clip(np.rint(r), 1, 255).astype(np.uint8)

    def session_mesh(self, spec: SessionSpec, rng: np.random.Generator) -> Mesh:
        """What changes: crowns by foliage, parked cars (drawn from rng), active construction, moved
        containers (their own stream, keyed on the date)."""
        parts = [self._crowns(spec.foliage), self._cars(spec.car_occupancy, rng)]
        for site in self.sites:
            if site.active(spec.ordinal):
                parts += [m for appear, m in site.parts if appear <= spec.ordinal]
        if self.containers is not None:
            parts.append(self.containers.session_mesh(spec.date_key))
        return Mesh.concat(parts)

    def _crowns(self, foliage: float) -> Mesh:
        t = self.trees
        d = ~t.conifer
        if not np.any(d):
            return Mesh.empty()
        # Bare crowns are a sparse shell of twigs; leaves make it denser and a little fuller.
        scale = 0.88 + 0.12 * foliage
        opacity = 255 * (0.1 + 0.8 * foliage)
        reflect = t.reflect[d] * (0.75 + 0.25 * foliage)  # bark-grey twigs reflect less than leaves
        radii = np.c_[t.crown_r[d], t.crown_r[d], 0.5 * t.crown_h[d]] * scale
        return ellipsoids(t.crown_centre()[d], radii, Kind.CANOPY, reflect, opacity,
                          lumpiness=t.lump[d].astype(np.float64))

    def _cars(self, occupancy: float, rng: np.random.Generator) -> Mesh:
        n = len(self.parking_xy)
        if n == 0:
            return Mesh.empty()
        # Fixed number of draws per slot keeps streams aligned whatever the occupancy.
        u = rng.random(n)
        kind = rng.integers(0, 3, n)  # sedan, SUV, van
        length = np.choose(kind, [rng.uniform(4.3, 4.9, n), rng.uniform(4.6, 5.1, n), rng.uniform(4.9, 5.4, n)])
        width = np.choose(kind, [rng.uniform(1.72, 1.85, n), rng.uniform(1.85, 2.0, n), rng.uniform(1.9, 2.0, n)])
        body_h = np.choose(kind, [rng.uniform(0.6, 0.7, n), rng.uniform(0.75, 0.9, n), rng.uniform(1.3, 1.6, n)])
        cabin_h = np.choose(kind, [rng.uniform(0.45, 0.55, n), rng.uniform(0.6, 0.75, n), rng.uniform(0.3, 0.45, n)])
        flip = np.where(rng.random(n) < 0.5, np.pi, 0.0)
        dyaw = rng.normal(0, np.deg2rad(2.5), n)
        dpos = rng.normal(0, 0.2, (n, 2))
        reflect = rng.uniform(25, 200, n)
        take = u < occupancy
        if not np.any(take):
            return Mesh.empty()
        yaw = (self.parking_yaw + flip + dyaw)[take]
        c = (self.parking_xy + dpos)[take]
        z = self.parking_z[take]
        L, W, bh, ch = length[take], width[take], body_h[take], cabin_h[take]
        fwd = np.c_[np.cos(yaw), np.sin(yaw)]
        body = boxes(c, yaw, np.c_[L, W, bh], z + 0.22, Kind.CAR, reflect[take])
        cabin = boxes(c - 0.08 * L[:, None] * fwd, yaw, np.c_[0.55 * L, 0.92 * W, ch], z + 0.22 + bh,
                      Kind.CAR, reflect[take] * 0.6)  # glass returns less
        return Mesh.concat([body, cabin])


# --------------------------------------------------------------------------- generation


def make_terrain(cfg: WorldConfig, x0: float, y0: float, x1: float, y1: float, rng: np.random.Generator
             ) -> Terrain:
    area = (x1 - x0) * (y1 - y0)
    k = max(int(area / 70.0**2), 3)
    bxy = np.c_[rng.uniform(x0, x1, k), rng.uniform(y0, y1, k)]
    sigma = rng.uniform(20.0, 70.0, k)
    amp = rng.normal(0.0, cfg.terrain_relief_m / 2.0, k)
    slope = rng.normal(0.0, 0.004, 2)
    res = cfg.terrain_res_m
    nx = int(np.ceil((x1 - x0) / res)) + 1
    ny = int(np.ceil((y1 - y0) / res)) + 1
    t = Terrain(slope, bxy, amp, sigma, x0, y0, res, np.zeros((nx, ny)))
    # Row-major order: each 2048-point chunk is a compact strip, so far bumps are pruned.
    gx, gy = np.meshgrid(x0 + res * np.arange(nx), y0 + res * np.arange(ny), indexing="ij")
    t.heights = t.height(np.c_[gx.ravel(), gy.ravel()]).reshape(nx, ny)
    return t


def path_rasters(net: PathNetwork, grid: Grid) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
    """Distance to the nearest path *edge* (negative on the path) and the ground class of paths."""
    mask = np.ones((grid.nx, grid.ny), bool)
    label = np.full((grid.nx, grid.ny), -1, np.int64)
    for e, pl in enumerate(net.polylines):
        seg = np.hypot(*np.diff(pl, axis=0).T)
        s = np.r_[0.0, np.cumsum(seg)]
        q = np.arange(0.0, s[-1] + 1e-9, grid.res / 2)
        pts = np.c_[np.interp(q, s, pl[:, 0]), np.interp(q, s, pl[:, 1])]
        i, j = grid.index(pts)
        mask[i, j] = False
        label[i, j] = e
    dist, (ii, jj) = distance_transform_edt(mask, sampling=grid.res, return_indices=True)
    near = label[ii, jj]
    hw = net.half_width[near]
    clear = (dist - hw).astype(np.float32)
    cls = np.full((grid.nx, grid.ny), Ground.GRASS, np.uint8)
    on = clear <= 0
    cls[on] = np.where(hw[on] > 2.0, Ground.ASPHALT, Ground.CONCRETE)
    return clear, cls


def _point_on_edge(net: PathNetwork, e: int, frac: float) -> tuple[F64, F64]:
    """Point at fraction `frac` of edge e's length and the unit tangent there."""
    pl = net.polylines[e]
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pl, axis=0).T))]
    q = frac * s[-1]
    k = int(np.clip(np.searchsorted(s, q) - 1, 0, len(pl) - 2))
    w = (q - s[k]) / max(s[k + 1] - s[k], 1e-9)
    p = pl[k] * (1 - w) + pl[k + 1] * w
    d = pl[k + 1] - pl[k]
    return p, d / max(float(np.hypot(*d)), 1e-9)


class Placer:
    """Rasters and rules for placing objects without collisions."""

    def __init__(self, grid: Grid, clear: NDArray[np.float32]):
        self.grid = grid
        self.clear = clear
        self.occ = np.zeros((grid.nx, grid.ny), bool)  # buildings, lots, sites (buffered)
        self.objs = np.zeros((grid.nx, grid.ny), bool)  # small objects

    def rect_free(self, c: F64, yaw: float, hl: float, hw: float, path_gap: float, buffer: float) -> bool:
        i, j = self.grid.rect_pixels(c, yaw, hl + buffer, hw + buffer)
        if len(i) == 0:
            return False
        if np.any(self.occ[i, j]) or np.any(self.objs[i, j]):
            return False
        i2, j2 = self.grid.rect_pixels(c, yaw, hl, hw)
        return bool(len(i2) and np.min(self.clear[i2, j2]) >= path_gap)

    def mark_rect(self, c: F64, yaw: float, hl: float, hw: float, buffer: float, small: bool = False) -> None:
        i, j = self.grid.rect_pixels(c, yaw, hl + buffer, hw + buffer)
        (self.objs if small else self.occ)[i, j] = True

    def point_free(self, xy: F64, path_gap: float, radius: float) -> NDArray[np.bool_]:
        """(n,) mask: points at least path_gap from path edges and radius from occupied/objects."""
        g = self.grid
        r = int(np.ceil(radius / g.res))
        i, j = g.index(xy)
        ok = self.clear[i, j] >= path_gap
        for di in range(-r, r + 1, max(r, 1)):
            for dj in range(-r, r + 1, max(r, 1)):
                ii = np.clip(i + di, 0, g.nx - 1)
                jj = np.clip(j + dj, 0, g.ny - 1)
                ok &= ~self.occ[ii, jj] & ~self.objs[ii, jj]
        inside = ((xy[:, 0] > g.x0) & (xy[:, 0] < g.x0 + g.nx * g.res)
                  & (xy[:, 1] > g.y0) & (xy[:, 1] < g.y0 + g.ny * g.res))
        return ok & inside

    def mark_points(self, xy: F64, radius: float) -> None:
        g = self.grid
        r = int(np.ceil(radius / g.res))
        i, j = g.index(xy)
        off = np.arange(-r, r + 1)
        ii = np.clip(i[:, None, None] + off[None, :, None], 0, g.nx - 1)
        jj = np.clip(j[:, None, None] + off[None, None, :], 0, g.ny - 1)
        self.objs[np.broadcast_to(ii, (len(i), len(off), len(off))),
                  np.broadcast_to(jj, (len(i), len(off), len(off)))] = True


def _adjacent_rect(net: PathNetwork, placer: Placer, rng: np.random.Generator, length: float,
                   depth: float, gap: float, tries: int = 60) -> tuple[F64, float] | None:
    """A free rectangle beside a random path edge (parking lots, construction sites)."""
    for _ in range(tries):
        e = int(rng.integers(len(net.edges)))
        p, d = _point_on_edge(net, e, float(rng.uniform(0.3, 0.7)))
        side = 1.0 if rng.random() < 0.5 else -1.0
        n = np.array([-d[1], d[0]]) * side
        c = p + n * (net.half_width[e] + gap + depth / 2)
        yaw = float(np.arctan2(d[1], d[0]))
        if placer.rect_free(c, yaw, length / 2, depth / 2, gap * 0.6, 1.0):
            return c, yaw
    return None


def _building_parts(rng: np.random.Generator, size: tuple[float, float], height: tuple[float, float]
                    ) -> list[tuple[float, float, float, float, float]]:
    """A footprint as boxes (u, v, length, width, height) in the building's frame."""
    lo, hi = size
    H = height[0] + (height[1] - height[0]) * rng.random() ** 1.7  # many low buildings, few towers
    L = rng.uniform(lo, hi)
    W = rng.uniform(max(lo, 0.35 * L), max(lo, min(hi, L)) + 1e-6)
    shape = rng.choice(4, p=[0.45, 0.3, 0.15, 0.1])
    parts = [(0.0, 0.0, L, W, H)]
    if shape == 1:  # L: a wing at one end
        wl, ww = rng.uniform(0.3, 0.5) * L, rng.uniform(0.5, 1.2) * W
        parts.append((L / 2 - wl / 2, W / 2 + ww / 2 - 0.2, wl, ww, H * rng.uniform(0.5, 1.0)))
    elif shape == 2:  # T: a wing in the middle
        wl, ww = rng.uniform(0.25, 0.4) * L, rng.uniform(0.5, 1.0) * W
        parts.append((0.0, W / 2 + ww / 2 - 0.2, wl, ww, H * rng.uniform(0.6, 1.0)))
    elif shape == 3:  # U: two wings
        wl, ww = rng.uniform(0.2, 0.3) * L, rng.uniform(0.6, 1.0) * W
        hw = H * rng.uniform(0.7, 1.0)
        parts.append((-L / 2 + wl / 2, W / 2 + ww / 2 - 0.2, wl, ww, hw))
        parts.append((L / 2 - wl / 2, W / 2 + ww / 2 - 0.2, wl, ww, hw))
    if rng.random() < 0.3:  # a taller tier on the main block
        parts.append((rng.uniform(-0.2, 0.2) * L, 0.0, 0.4 * L, 0.6 * W, H * rng.uniform(1.2, 1.6)))
    return parts


def place_buildings(cfg: WorldConfig, placer: Placer, domain: tuple[float, float, float, float],
                     terrain: Terrain, rng: np.random.Generator
                     ) -> tuple[list[Mesh], list[tuple[F64, float, F64, float]]]:
    x0, x1, y0, y1 = domain
    target = cfg.building_coverage * (x1 - x0) * (y1 - y0)
    covered = 0.0
    meshes: list[Mesh] = []
    footprints: list[tuple[F64, float, F64, float]] = []
    attempts = 0
    max_attempts = 400 + int(60 * target / max(float(np.mean(cfg.building_size_m) ** 2), 1.0))
    while covered < target and attempts < max_attempts:
        attempts += 1
        c = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        yaw = float(rng.normal(0, 0.03) if rng.random() < 0.7 else rng.uniform(-np.pi, np.pi))
        parts = _building_parts(rng, cfg.building_size_m, cfg.building_height_m)
        cy, sy = np.cos(yaw), np.sin(yaw)
        centres = [c + np.array([cy * u - sy * v, sy * u + cy * v]) for u, v, *_ in parts]
        ok = all(placer.rect_free(pc, yaw, p[2] / 2, p[3] / 2, cfg.path_clearance_m, 2.0)
                 for pc, p in zip(centres, parts, strict=True))
        if not ok:
            continue
        corners = []
        for pc, p in zip(centres, parts, strict=True):
            hl, hw = p[2] / 2, p[3] / 2
            for a, b in ((hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw)):
                corners.append(pc + [cy * a - sy * b, sy * a + cy * b])
        zb = float(np.min(terrain.height(np.array(corners)))) - 0.5
        reflect = rng.uniform(45, 130)
        cs = np.array(centres)
        # Each part stands on the lowest corner (no gap on slopes) and rises its height above the
        # ground at its centre.
        size = np.array([[p[2], p[3], p[4]] for p in parts])
        size[:, 2] += terrain.height(cs) - zb
        meshes.append(boxes(cs, np.full(len(parts), yaw), size, zb, Kind.BUILDING, reflect))
        # Roof plant on the main block: boxes that stick out of the roof line.
        for _ in range(int(rng.integers(0, 4))):
            u = rng.uniform(-0.35, 0.35) * parts[0][2]
            v = rng.uniform(-0.35, 0.35) * parts[0][3]
            rc = c + [cy * u - sy * v, sy * u + cy * v]
            rs = [rng.uniform(1.5, 5.0), rng.uniform(1.5, 4.0), rng.uniform(1.0, 3.0)]
            meshes.append(boxes(rc, yaw, rs, zb + size[0, 2], Kind.BUILDING, reflect * 0.8))
        for pc, p in zip(centres, parts, strict=True):
            placer.mark_rect(pc, yaw, p[2] / 2, p[3] / 2, 2.0)
            footprints.append((pc, yaw, np.array([p[2], p[3]]), float(p[4])))
            covered += p[2] * p[3]
    return meshes, footprints


def _lot_slots(c: F64, yaw: float, length: float, depth: float) -> tuple[F64, F64]:
    """Perpendicular slots (2.7 m x 5 m) in rows facing aisles: centres (s, 2), car yaw (s,)."""
    rows_v = []
    n_double = max(int(depth // 16), 1)
    for k in range(n_double):
        base = -depth / 2 + 16.0 * k
        rows_v += [base + 2.5, base + 13.5]
    us = np.arange(-length / 2 + 1.35, length / 2 - 1.35 + 1e-9, 2.7)
    cy, sy = np.cos(yaw), np.sin(yaw)
    pts, yaws = [], []
    for v in rows_v:
        for u in us:
            pts.append(c + [cy * u - sy * v, sy * u + cy * v])
            yaws.append(yaw + np.pi / 2)
    return np.array(pts).reshape(-1, 2), np.array(yaws)


def _paint_lot(grid: Grid, cls: NDArray[np.uint8], c: F64, yaw: float, length: float, depth: float) -> None:
    i, j = grid.rect_pixels(c, yaw, length / 2, depth / 2)
    cls[i, j] = Ground.ASPHALT
    cy, sy = np.cos(yaw), np.sin(yaw)
    n_double = max(int(depth // 16), 1)
    for k in range(n_double):
        base = -depth / 2 + 16.0 * k
        for v in (base + 2.5, base + 13.5):
            for u in np.arange(-length / 2, length / 2 + 1e-9, 2.7):
                lc = c + [cy * u - sy * v, sy * u + cy * v]
                ii, jj = grid.rect_pixels(lc, yaw, 0.15, 2.4)
                cls[ii, jj] = Ground.PAINT


def _construction_site(net: PathNetwork, placer: Placer, terrain: Terrain, rng: np.random.Generator,
                       index: int) -> ConstructionSite | None:
    length, depth = rng.uniform(16, 30), rng.uniform(12, 22)
    found = _adjacent_rect(net, placer, rng, length, depth, 2.5)
    if found is None:
        return None
    c, yaw = found
    placer.mark_rect(c, yaw, length / 2, depth / 2, 1.5)
    y0 = datetime.date(2012, 1, 1).toordinal()
    if index == 0:  # one long-running site: seen by most spring-to-winter test sessions
        start = y0 + int(rng.integers(95, 150))
        end = datetime.date(2013, 6, 1).toordinal()
    else:
        start = y0 + int(rng.integers(60, 280))
        end = start + int(rng.integers(90, 260))
    site = ConstructionSite(centre=c, yaw=yaw, size=np.array([length, depth]), start=start, end=end)
    dur = end - start
    cy, sy = np.cos(yaw), np.sin(yaw)

    def at(u: float, v: float) -> F64:
        return c + np.array([cy * u - sy * v, sy * u + cy * v])

    def z(p: F64) -> float:
        return float(terrain.height(np.atleast_2d(p))[0])

    hl, hd = length / 2 - 0.4, depth / 2 - 0.4
    # Perimeter fence with a gate on the path side (v < 0 faces the path? either side: pick -v).
    corners = [at(-hl, -hd), at(hl, -hd), at(hl, hd), at(-hl, hd)]
    segs = []
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        n = max(int(np.ceil(np.hypot(*(b - a)) / 4.0)), 1)
        for k in range(n):
            segs.append((a + (b - a) * k / n, a + (b - a) * (k + 1) / n))
    gate = int(rng.integers(0, max(len(segs) // 4, 1)))
    segs = [s for k, s in enumerate(segs) if k != gate]
    p0 = np.array([s[0] for s in segs])
    p1 = np.array([s[1] for s in segs])
    mid = (p0 + p1) / 2
    fence_reflect = 200.0 if rng.random() < 0.5 else 110.0  # orange safety netting or plain mesh
    site.parts.append((start, wall_mesh(p0, p1, terrain.height(mid) - 0.1, 2.0, 0.05, Kind.FENCE,
                                         fence_reflect, 115)))
    # Containers, material piles, an excavator, barriers, cones: appear during the first 40%.
    for _ in range(int(rng.integers(1, 3))):
        p = at(rng.uniform(-0.6, 0.6) * hl, rng.uniform(-0.5, 0.5) * hd)
        site.parts.append((start + int(rng.uniform(0, 0.4) * dur),
                           boxes(p, yaw + rng.choice([0, np.pi / 2]), [6.06, 2.44, 2.59], z(p) - 0.05,
                                 Kind.CONSTRUCTION, rng.uniform(110, 170))))
    n_piles = int(rng.integers(2, 5))
    pc = np.array([at(rng.uniform(-0.8, 0.8) * hl, rng.uniform(-0.8, 0.8) * hd) for _ in range(n_piles)])
    site.parts.append((start + int(rng.uniform(0.05, 0.4) * dur),
                       boxes(pc, rng.uniform(-np.pi, np.pi, n_piles),
                             np.c_[rng.uniform(1, 4, n_piles), rng.uniform(1, 4, n_piles),
                                   rng.uniform(0.5, 2.5, n_piles)],
                             terrain.height(pc) - 0.1, Kind.CONSTRUCTION, 60)))
    if rng.random() < 0.7:
        p = at(rng.uniform(-0.5, 0.5) * hl, rng.uniform(-0.5, 0.5) * hd)
        cab_yaw = rng.uniform(-np.pi, np.pi)
        zz = z(p)
        cab = boxes(p, cab_yaw, [3.0, 2.5, 2.8], zz, Kind.CONSTRUCTION, 185)
        tip = np.r_[p + 5.5 * np.array([np.cos(cab_yaw), np.sin(cab_yaw)]), zz + 0.5]
        boom = oriented_prisms(np.r_[p, zz + 2.6][None], tip[None], 0.35, Kind.CONSTRUCTION, 185)
        site.parts.append((start + int(rng.uniform(0.1, 0.4) * dur), Mesh.concat([cab, boom])))
    # Barriers and cones along the fence side nearer the path.
    n_bar = int(rng.integers(2, 6))
    bp = np.array([at(-hl + 1.6 + 3.2 * k, -hd - 1.2) for k in range(n_bar)])
    site.parts.append((start, boxes(bp, yaw, [3.0, 0.6, 0.8], terrain.height(bp) - 0.02,
                                    Kind.CONSTRUCTION, 150)))
    n_cone = int(rng.integers(3, 8))
    cp = np.array([at(-hl + 2.0 * k + 8.0, -hd - 2.2) for k in range(n_cone)])
    site.parts.append((start, cones(cp, 0.18, terrain.height(cp), terrain.height(cp) + 0.7,
                                    Kind.CONSTRUCTION, 225)))
    return site


def wall_mesh(p0: F64, p1: F64, z0: F64, height: float | F64, thickness: float, kind: Kind,
               reflect: float | F64, opacity: float) -> Mesh:
    d = p1 - p0
    length = np.hypot(d[:, 0], d[:, 1])
    yaw = np.arctan2(d[:, 1], d[:, 0])
    n = len(p0)
    h = np.broadcast_to(np.asarray(height, float), (n,))
    return boxes((p0 + p1) / 2, yaw, np.c_[length + thickness, np.full(n, thickness), h + 0.1], z0, kind,
                 reflect, opacity)


def _along(net: PathNetwork, e: int, spacing: float, jitter: float, rng: np.random.Generator
           ) -> tuple[F64, F64]:
    """Points every ~spacing along edge e (away from its ends) and the unit tangent at each."""
    pl = net.polylines[e]
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pl, axis=0).T))]
    L = s[-1]
    at_s: list[float] = []
    pos = rng.uniform(0.3, 1.0) * spacing
    while pos < L - 2.0:
        if pos > 2.0:
            at_s.append(pos)
        pos += spacing * rng.uniform(1 - jitter, 1 + jitter)
    q = np.array(at_s)
    if len(q) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    p = np.c_[np.interp(q, s, pl[:, 0]), np.interp(q, s, pl[:, 1])]
    k = np.clip(np.searchsorted(s, q) - 1, 0, len(pl) - 2)
    d = pl[k + 1] - pl[k]
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    return p, d


def generate_campus(cfg: WorldConfig, seed: int) -> World:
    """The campus for `seed` (deterministic: the same config and seed give the same world). The yard builds on
    this module's pieces (services.sim.yard); services.sim.worlds.generate_world picks between them."""
    ss = np.random.SeedSequence([seed, 0xC0FFEE])
    r_net, r_ter, r_lots, r_bld, r_small, r_tree, r_tex = (np.random.default_rng(s) for s in ss.spawn(7))
    hx, hy = cfg.size_x_m / 2, cfg.size_y_m / 2
    inset = min(10.0, 0.08 * min(cfg.size_x_m, cfg.size_y_m))
    net = generate_network((-hx + inset, hx - inset), (-hy + inset, hy - inset), cfg.path_spacing_m,
                           cfg.path_removal, cfg.path_curviness, cfg.held_out_fraction, r_net)
    dom = (-hx - cfg.outskirts_m, hx + cfg.outskirts_m, -hy - cfg.outskirts_m, hy + cfg.outskirts_m)
    m = cfg.outskirts_m + cfg.terrain_margin_m
    tx0, tx1, ty0, ty1 = -hx - m, hx + m, -hy - m, hy + m
    terrain = make_terrain(cfg, tx0, ty0, tx1, ty1, r_ter)
    grid = Grid(tx0, ty0, RASTER_RES, int(np.ceil((tx1 - tx0) / RASTER_RES)), int(np.ceil((ty1 - ty0) / RASTER_RES)))
    clear, cls = path_rasters(net, grid)
    placer = Placer(grid, clear)
    # Keep everything but terrain inside the built domain.
    gx, gy = grid.centres()
    outside = ((gx[:, None] < dom[0]) | (gx[:, None] > dom[1]) | (gy[None, :] < dom[2]) | (gy[None, :] > dom[3]))
    placer.occ |= outside

    static: list[Mesh] = [terrain.mesh()]
    # Construction sites and parking lots first: they need open ground next to a path.
    sites = []
    for k in range(cfg.construction_sites):
        site = _construction_site(net, placer, terrain, r_lots, k)
        if site is not None:
            sites.append(site)
    slot_xy, slot_yaw = [np.zeros((0, 2))], [np.zeros(0)]
    lots = []
    for _ in range(cfg.parking_lots):
        length = float(r_lots.uniform(20, 50))
        depth = 16.0 if r_lots.random() < 0.6 else 32.0
        found = _adjacent_rect(net, placer, r_lots, length, depth, 2.0)
        if found is None:
            continue
        c, yaw = found
        placer.mark_rect(c, yaw, length / 2, depth / 2, 1.0)
        _paint_lot(grid, cls, c, yaw, length, depth)
        xy, yw = _lot_slots(c, yaw, length, depth)
        slot_xy.append(xy)
        slot_yaw.append(yw)
        lots.append((c, yaw, np.array([length, depth])))
        # A low wall along the lot's far long side.
        cy, sy = np.cos(yaw), np.sin(yaw)
        a = c + np.array([cy * -length / 2 - sy * depth / 2, sy * -length / 2 + cy * depth / 2])
        b = c + np.array([cy * length / 2 - sy * depth / 2, sy * length / 2 + cy * depth / 2])
        mid = ((a + b) / 2)[None]
        static.append(wall_mesh(a[None], b[None], terrain.height(mid) - 0.1, 0.7, 0.3, Kind.WALL, 90, 255))

    bmeshes, footprints = place_buildings(cfg, placer, dom, terrain, r_bld)
    static += bmeshes

    # Street parking: a lane of parallel slots beside some edges.
    for e in range(len(net.edges)):
        if r_small.random() >= cfg.street_parking_probability:
            continue
        p, d = _along(net, e, 6.5, 0.05, r_small)
        side = 1.0 if r_small.random() < 0.5 else -1.0
        nrm = np.c_[-d[:, 1], d[:, 0]] * side
        q = p + nrm * (net.half_width[e] + 1.8)
        ok = placer.point_free(q, 0.8, 1.5)
        if np.any(ok):
            slot_xy.append(q[ok])
            slot_yaw.append(np.arctan2(d[ok, 1], d[ok, 0]))
            placer.mark_points(q[ok], 1.5)
    parking_xy = np.concatenate(slot_xy)
    parking_yaw = np.concatenate(slot_yaw)

    # Walls, mesh fences and hedges beside paths.
    walls: list[tuple[F64, F64, int]] = []
    for e in range(len(net.edges)):
        if r_small.random() >= cfg.wall_probability:
            continue
        kind = [Kind.WALL, Kind.FENCE, Kind.HEDGE][int(r_small.choice(3, p=[0.45, 0.25, 0.3]))]
        height = {Kind.WALL: r_small.uniform(0.5, 1.5), Kind.FENCE: r_small.uniform(1.2, 2.2),
                  Kind.HEDGE: r_small.uniform(0.9, 1.8)}[kind]
        thick = {Kind.WALL: 0.3, Kind.FENCE: 0.06, Kind.HEDGE: 0.8}[kind]
        opacity = {Kind.WALL: 255, Kind.FENCE: 110, Kind.HEDGE: 235}[kind]
        reflect = {Kind.WALL: r_small.uniform(60, 120), Kind.FENCE: 90, Kind.HEDGE: 70}[kind]
        p, d = _along(net, e, 3.0, 0.0, r_small)
        if len(p) < 3:
            continue
        run = int(r_small.integers(3, min(len(p), 12) + 1))
        k0 = int(r_small.integers(0, len(p) - run + 1))
        p, d = p[k0:k0 + run], d[k0:k0 + run]
        side = 1.0 if r_small.random() < 0.5 else -1.0
        off = net.half_width[e] + r_small.uniform(0.8, 2.5) + thick / 2
        q = p + np.c_[-d[:, 1], d[:, 0]] * side * off
        ok = placer.point_free(q, 0.3, 0.5)
        a, b = q[:-1], q[1:]
        seg_ok = ok[:-1] & ok[1:]
        if not np.any(seg_ok):
            continue
        a, b = a[seg_ok], b[seg_ok]
        mid = (a + b) / 2
        static.append(wall_mesh(a, b, terrain.height(mid) - 0.1, height, thick, kind, reflect, opacity))
        placer.mark_points(np.concatenate([a, b]), 0.6)
        walls += [(a[k], b[k], int(kind)) for k in range(len(a))]

    # Lamp posts along paths, alternating sides; signs and bollards near nodes; benches.
    lamps, lamp_dir = [], []
    for e in range(len(net.edges)):
        p, d = _along(net, e, cfg.pole_spacing_m, 0.2, r_small)
        if len(p) == 0:
            continue
        sides = np.where(np.arange(len(p)) % 2 == 0, 1.0, -1.0) * (1.0 if r_small.random() < 0.5 else -1.0)
        nrm = np.c_[-d[:, 1], d[:, 0]] * sides[:, None]
        q = p + nrm * (net.half_width[e] + 0.7 + r_small.uniform(0, 0.3, len(p)))[:, None]
        ok = placer.point_free(q, 0.3, 0.5)
        lamps.append(q[ok])
        lamp_dir.append(-nrm[ok])
    lamp_xy = np.concatenate(lamps) if lamps else np.zeros((0, 2))
    lamp_d = np.concatenate(lamp_dir) if lamp_dir else np.zeros((0, 2))
    n = len(lamp_xy)
    lz = terrain.height(lamp_xy) if n else np.zeros(0)
    lh = r_small.uniform(4.0, 8.0, n)
    static.append(prisms(lamp_xy, r_small.uniform(0.08, 0.14, n), lz - 0.2, lz + lh, Kind.POLE, 95))
    static.append(boxes(lamp_xy + 0.35 * lamp_d, np.arctan2(lamp_d[:, 1], lamp_d[:, 0]), [0.8, 0.3, 0.25],
                        lz + lh - 0.25, Kind.POLE, 120))
    placer.mark_points(lamp_xy, 0.6)
    poles = [lamp_xy]
    inc = net.incident()
    sign_xy, sign_d, bol_xy = [], [], []
    for v in range(len(net.nodes)):
        for e in inc[v]:
            frm = net.edge_points(e, v)
            d = frm[min(4, len(frm) - 1)] - frm[0]
            d = d / max(float(np.hypot(*d)), 1e-9)
            nrm = np.array([-d[1], d[0]]) * (1.0 if r_small.random() < 0.5 else -1.0)
            u = r_small.random()
            if u < 0.3:
                sign_xy.append(frm[0] + d * r_small.uniform(4, 8) + nrm * (net.half_width[e] + 0.8))
                sign_d.append(d)
            elif u < 0.45:
                for k in range(int(r_small.integers(3, 6))):
                    bol_xy.append(frm[0] + d * (5.0 + 1.6 * k) + nrm * (net.half_width[e] + 0.4))
    if sign_xy:
        sxy, sd = np.array(sign_xy), np.array(sign_d)
        ok = placer.point_free(sxy, 0.3, 0.4)
        sxy, sd = sxy[ok], sd[ok]
        sz = terrain.height(sxy) if len(sxy) else np.zeros(0)
        static.append(prisms(sxy, 0.04, sz - 0.1, sz + 2.4, Kind.POLE, 100, sides=6))
        static.append(boxes(sxy, np.arctan2(sd[:, 1], sd[:, 0]) + np.pi / 2, [0.6, 0.04, 0.55], sz + 1.8,
                            Kind.SIGN, 235))
        placer.mark_points(sxy, 0.5)
        poles.append(sxy)
    if bol_xy:
        bxy = np.array(bol_xy)
        bxy = bxy[placer.point_free(bxy, 0.1, 0.3)]
        bz = terrain.height(bxy) if len(bxy) else np.zeros(0)
        static.append(prisms(bxy, 0.1, bz - 0.1, bz + 0.9, Kind.POLE, 150, sides=8))
        placer.mark_points(bxy, 0.4)
        poles.append(bxy)
    for e in range(len(net.edges)):
        if r_small.random() >= 0.3:
            continue
        p, d = _point_on_edge(net, e, float(r_small.uniform(0.2, 0.8)))
        side = 1.0 if r_small.random() < 0.5 else -1.0
        nrm = np.array([-d[1], d[0]]) * side
        q = p + nrm * (net.half_width[e] + 1.2)
        if not placer.point_free(q[None], 0.5, 1.0)[0]:
            continue
        yaw = float(np.arctan2(d[1], d[0]))
        bench_z = float(terrain.height(q[None])[0])
        static.append(boxes(q, yaw, [1.8, 0.5, 0.45], bench_z, Kind.BENCH, 70))
        static.append(boxes(q + nrm * 0.25, yaw, [1.8, 0.08, 0.9], bench_z, Kind.BENCH, 70))
        placer.mark_points(q[None], 1.0)

    trees = _place_trees(cfg, net, placer, terrain, dom, r_tree)
    static += _static_tree_meshes(trees)
    tex = ground_texture(grid, r_tex)
    return World(config=cfg, seed=seed, extent=(-hx, hx, -hy, hy), grid=grid, terrain=terrain, network=net,
                 clear=clear, ground_class=cls, ground_texture=tex, static_mesh=Mesh.concat(static), trees=trees,
                 parking_xy=parking_xy, parking_yaw=parking_yaw,
                 parking_z=terrain.height(parking_xy) if len(parking_xy) else np.zeros(0),
                 lots=lots, sites=sites, buildings=footprints, walls=walls,
                 poles_xy=np.concatenate(poles) if poles else np.zeros((0, 2)))


def ground_texture(grid: Grid, rng: np.random.Generator) -> NDArray[np.int8]:
    """(nx, ny) int8 smooth noise: the ground's reflectivity texture around its class mean."""
    tex = gaussian_filter(rng.normal(size=(grid.nx, grid.ny)), 1.5)
    return np.clip(tex / max(float(np.std(tex)), 1e-9) * 50, -127, 127).astype(np.int8)


def _place_trees(cfg: WorldConfig, net: PathNetwork, placer: Placer, terrain: Terrain,
                 dom: tuple[float, float, float, float], rng: np.random.Generator) -> Trees:
    cand = []
    for e in range(len(net.edges)):
        for side in (1.0, -1.0):
            if rng.random() >= 0.7:
                continue
            p, d = _along(net, e, cfg.tree_row_spacing_m, 0.25, rng)
            if len(p) == 0:
                continue
            nrm = np.c_[-d[:, 1], d[:, 0]] * side
            q = p + nrm * (net.half_width[e] + rng.uniform(2.0, 4.0, len(p)))[:, None]
            cand.append(q[rng.random(len(q)) > 0.2])
    # Groves on open ground.
    x0, x1, y0, y1 = dom
    n_groves = int(rng.poisson(cfg.tree_grove_density * (x1 - x0) * (y1 - y0) / 1000.0 / 6.0))
    gc = np.c_[rng.uniform(x0, x1, n_groves), rng.uniform(y0, y1, n_groves)]
    for c in gc:
        k = int(rng.integers(2, 11))
        cand.append(c + rng.normal(0, 7.0, (k, 2)))
    pts = np.concatenate(cand) if cand else np.zeros((0, 2))
    kept: list[F64] = []
    for q in pts:  # sequential: each tree blocks the ones after it
        if placer.point_free(q[None], 1.2, 1.0)[0]:  # a trunk needs little room; crowns may touch
            kept.append(q)
            placer.mark_points(q[None], 1.5)
    xy = np.array(kept).reshape(-1, 2)
    n = len(xy)
    conifer = rng.random(n) < cfg.conifer_share
    trunk_r = np.where(conifer, rng.uniform(0.15, 0.3, n), rng.uniform(0.12, 0.35, n))
    crown_base = np.where(conifer, rng.uniform(0.3, 1.2, n), rng.uniform(1.8, 3.5, n))
    crown_r = np.where(conifer, rng.uniform(1.5, 3.5, n), rng.uniform(2.0, 5.0, n))
    crown_h = np.where(conifer, rng.uniform(5.0, 13.0, n), rng.uniform(3.0, 7.0, n))
    nv = icosphere_vertex_count(1)
    lump = np.clip(1.0 + 0.16 * rng.standard_normal((n, nv)), 0.7, 1.3).astype(np.float32)
    z0 = terrain.height(xy) if n else np.zeros(0)
    # Main branches of deciduous trees: from the trunk top out towards the crown's surface.
    p0s, p1s, rs = [], [], []
    for i in np.flatnonzero(~conifer).tolist():
        k = int(rng.integers(4, 8))
        top = np.r_[xy[i], z0[i] + crown_base[i] + 0.3 * crown_h[i]]
        az = rng.uniform(0, 2 * np.pi, k)
        up = rng.uniform(0.2, 0.9, k)
        d = np.c_[np.cos(az) * np.cos(up), np.sin(az) * np.cos(up), np.sin(up)]
        reach = 0.8 * np.c_[crown_r[i] * np.ones(k), crown_r[i] * np.ones(k), 0.5 * crown_h[i] * np.ones(k)]
        p0s.append(np.repeat(top[None], k, 0))
        p1s.append(top + d * reach)
        rs.append(np.full(k, 0.3 * trunk_r[i]))

    def cat(a: list[F64], width: int) -> F64:
        return np.concatenate(a) if a else np.zeros((0, width))

    return Trees(xy=xy, z0=z0, trunk_r=trunk_r, crown_base=crown_base, crown_r=crown_r, crown_h=crown_h,
                 conifer=conifer, lump=lump, branch_p0=cat(p0s, 3), branch_p1=cat(p1s, 3),
                 branch_r=np.concatenate(rs) if rs else np.zeros(0), reflect=rng.uniform(55, 95, n))


def _static_tree_meshes(t: Trees) -> list[Mesh]:
    if len(t.xy) == 0:
        return []
    trunk_top = np.where(t.conifer, t.crown_base + 1.0, t.crown_base + 0.6 * t.crown_h)
    out = [prisms(t.xy, t.trunk_r, t.z0 - 0.2, t.z0 + trunk_top, Kind.TRUNK, 45)]
    if len(t.branch_p0):
        out.append(oriented_prisms(t.branch_p0, t.branch_p1, t.branch_r, Kind.BRANCH, 45))
    c = t.conifer
    if np.any(c):
        out.append(cones(t.xy[c], t.crown_r[c], t.z0[c] + t.crown_base[c],
                         t.z0[c] + t.crown_base[c] + t.crown_h[c], Kind.CONIFER, t.reflect[c] * 0.9, 220))
    return out
