"""A container yard: open paving, blocks of identical containers on a regular grid, identical
high-mast lights, buildings only beyond the perimeter fence. Hard for global localisation: one
block looks like the next, and the containers that would tell them apart move between sessions.

Layout (REP-103 `map`, x North, y West, metres): aisles on a regular grid (no jitter, no curves):
along the rows (x) every `row_aisle_spacing_m` in y, across them (y) every `path_spacing_m` in x.
Each cell between aisles holds one block of rows x bays of container slots (long axis along x;
40 ft or 20 ft boxes per block; a share of cells is left open), stacks of 0..K containers. The
campus's pieces are reused: the path network and its rasters, terrain, building placement (only
outside the fence), meshes; the stacks change per session (services/sim/containers.py).
"""

from __future__ import annotations

import numpy as np

from services.sim.config import WorldConfig, YardConfig
from services.sim.containers import ContainerStacks
from services.sim.meshes import Kind, Mesh, boxes, icosphere_vertex_count, prisms
from services.sim.routes import PathNetwork, generate_network
from services.sim.world import (
    F64,
    RASTER_RES,
    Grid,
    Ground,
    Placer,
    Terrain,
    Trees,
    World,
    ground_texture,
    make_terrain,
    path_rasters,
    place_buildings,
    wall_mesh,
)

FENCE_HEIGHT_M = 2.4
FENCE_SEGMENT_M = 4.0
MAST_RADIUS_M = 0.25


def _grid_lines(net: PathNetwork) -> tuple[F64, F64]:
    """The x of the cross aisles and the y of the row aisles (the node coordinates: with no jitter,
    every node of a grid line has the same float)."""
    return np.unique(net.nodes[:, 0]), np.unique(net.nodes[:, 1])


def _blocks(yc: YardConfig, xs: F64, ys: F64, terrain: Terrain, seed_rng: np.random.Generator
            ) -> ContainerStacks:
    """Container slots of every cell between aisles (draws: two per cell, then per-slot arrays)."""
    W = yc.container_width_m
    xy_l, len_l, blk_l = [], [], []
    n_block = 0
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            empty = seed_rng.random() < yc.empty_block_share
            L = yc.container_lengths_m[0] if seed_rng.random() < yc.long_container_share else yc.container_lengths_m[1]
            if empty:
                continue
            x_lo = xs[i] + yc.cross_aisle_half_width_m + yc.block_clearance_m
            x_hi = xs[i + 1] - yc.cross_aisle_half_width_m - yc.block_clearance_m
            y_lo = ys[j] + yc.row_aisle_half_width_m + yc.block_clearance_m
            y_hi = ys[j + 1] - yc.row_aisle_half_width_m - yc.block_clearance_m
            n_bays = int((x_hi - x_lo + yc.bay_gap_m) // (L + yc.bay_gap_m))
            n_rows = int((y_hi - y_lo + yc.row_gap_m) // (W + yc.row_gap_m))
            if n_bays < 1 or n_rows < 1:
                continue
            bx = (x_lo + x_hi) / 2 + (np.arange(n_bays) - (n_bays - 1) / 2) * (L + yc.bay_gap_m)
            by = (y_lo + y_hi) / 2 + (np.arange(n_rows) - (n_rows - 1) / 2) * (W + yc.row_gap_m)
            gx, gy = np.meshgrid(bx, by, indexing="ij")
            xy_l.append(np.c_[gx.ravel(), gy.ravel()])
            len_l.append(np.full(gx.size, L))
            blk_l.append(np.full(gx.size, n_block, np.int64))
            n_block += 1
    xy = np.concatenate(xy_l) if xy_l else np.zeros((0, 2))
    S, K = len(xy), len(yc.tier_probabilities) - 1
    p = np.asarray(yc.tier_probabilities, float)
    base = seed_rng.choice(K + 1, S, p=p / p.sum()).astype(np.int64)
    paint = seed_rng.uniform(40.0, 200.0, (S, K))  # painted steel: any colour, any brightness
    offset = np.clip(seed_rng.normal(0.0, 0.03, (S, K, 2)), -0.08, 0.08)  # set down within centimetres
    turn = np.clip(seed_rng.normal(0.0, 0.003, (S, K)), -0.01, 0.01)
    return ContainerStacks(seed=int(seed_rng.integers(2**31)), width=W, height=yc.container_height_m, xy=xy,
                           yaw=np.zeros(S), length=np.concatenate(len_l) if len_l else np.zeros(0),
                           z0=terrain.height(xy) - 0.02 if S else np.zeros(0), base=base, paint=paint,
                           offset=offset, turn=turn,
                           block=np.concatenate(blk_l) if blk_l else np.zeros(0, np.int64),
                           moved_share=yc.moved_share, net_change_share=yc.net_change_share)


def _fence(x0: float, x1: float, y0: float, y1: float, terrain: Terrain) -> tuple[Mesh, list[tuple[F64, F64, int]]]:
    """A mesh fence around the rectangle, in ~4 m panels."""
    corners = [np.array(c) for c in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    p0, p1 = [], []
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        n = max(int(np.ceil(np.hypot(*(b - a)) / FENCE_SEGMENT_M)), 1)
        t = np.arange(n + 1)[:, None] / n
        pts = a + (b - a) * t
        p0.append(pts[:-1])
        p1.append(pts[1:])
    a_, b_ = np.concatenate(p0), np.concatenate(p1)
    mesh = wall_mesh(a_, b_, terrain.height((a_ + b_) / 2) - 0.1, FENCE_HEIGHT_M, 0.06, Kind.FENCE, 90, 110)
    return mesh, [(a_[k], b_[k], int(Kind.FENCE)) for k in range(len(a_))]


def _masts(yc: YardConfig, xs: F64, ys: F64, terrain: Terrain) -> tuple[Mesh, F64]:
    """Identical high-mast lights, one at the same corner of every aisle crossing."""
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    d = np.array([yc.cross_aisle_half_width_m + 0.6, yc.row_aisle_half_width_m + 0.6])
    xy = np.c_[gx.ravel(), gy.ravel()] + d
    z = terrain.height(xy)
    pole = prisms(xy, MAST_RADIUS_M, z - 0.2, z + yc.mast_height_m, Kind.POLE, 95)
    head = boxes(xy, 0.0, [1.6, 1.6, 0.6], z + yc.mast_height_m - 0.3, Kind.POLE, 140)
    return Mesh.concat([pole, head]), xy


def _no_trees() -> Trees:
    z2, z3 = np.zeros((0, 2)), np.zeros((0, 3))
    z = np.zeros(0)
    return Trees(xy=z2, z0=z, trunk_r=z, crown_base=z, crown_r=z, crown_h=z, conifer=np.zeros(0, bool),
                 lump=np.zeros((0, icosphere_vertex_count(1)), np.float32), branch_p0=z3, branch_p1=z3,
                 branch_r=z, reflect=z)


def generate_yard(cfg: WorldConfig, yc: YardConfig, seed: int) -> World:
    """The container yard for `seed` (deterministic: the same config and seed give the same world)."""
    ss = np.random.SeedSequence([seed, 0x7A2D])
    r_net, r_ter, r_bld, r_box, r_tex = (np.random.default_rng(s) for s in ss.spawn(5))
    hx, hy = cfg.size_x_m / 2, cfg.size_y_m / 2
    inset = min(10.0, 0.08 * min(cfg.size_x_m, cfg.size_y_m))
    net = generate_network((-hx + inset, hx - inset), (-hy + inset, hy - inset), cfg.path_spacing_m,
                           cfg.path_removal, cfg.path_curviness, cfg.held_out_fraction, r_net, jitter=0.0,
                           spacing_y=yc.row_aisle_spacing_m)
    a, b = net.nodes[net.edges[:, 0]], net.nodes[net.edges[:, 1]]
    along_rows = np.abs(b[:, 0] - a[:, 0]) > np.abs(b[:, 1] - a[:, 1])
    net.half_width = np.where(along_rows, yc.row_aisle_half_width_m, yc.cross_aisle_half_width_m)
    dom = (-hx - cfg.outskirts_m, hx + cfg.outskirts_m, -hy - cfg.outskirts_m, hy + cfg.outskirts_m)
    m = cfg.outskirts_m + cfg.terrain_margin_m
    tx0, tx1, ty0, ty1 = -hx - m, hx + m, -hy - m, hy + m
    terrain = make_terrain(cfg, tx0, ty0, tx1, ty1, r_ter)
    grid = Grid(tx0, ty0, RASTER_RES, int(np.ceil((tx1 - tx0) / RASTER_RES)), int(np.ceil((ty1 - ty0) / RASTER_RES)))
    clear, cls = path_rasters(net, grid)
    xs, ys = _grid_lines(net)
    f = yc.fence_margin_m
    fx0, fx1, fy0, fy1 = xs[0] - f, xs[-1] + f, ys[0] - f, ys[-1] + f
    # Inside the fence: paving, asphalt aisles with painted edges; beyond it: grass.
    gx, gy = grid.centres()

    def within(margin: float) -> np.ndarray:
        return (((gx[:, None] > fx0 - margin) & (gx[:, None] < fx1 + margin))
                & ((gy[None, :] > fy0 - margin) & (gy[None, :] < fy1 + margin)))

    inside = within(0.0)
    cls[inside & (cls == Ground.GRASS)] = Ground.CONCRETE
    cls[inside & (clear > -0.6) & (clear <= 0)] = Ground.PAINT
    placer = Placer(grid, clear)
    outside = ((gx[:, None] < dom[0]) | (gx[:, None] > dom[1]) | (gy[None, :] < dom[2]) | (gy[None, :] > dom[3]))
    placer.occ |= outside
    placer.occ |= within(3.0)  # buildings only beyond the fence
    static: list[Mesh] = [terrain.mesh()]
    bmeshes, footprints = place_buildings(cfg, placer, dom, terrain, r_bld)
    static += bmeshes
    fence, walls = _fence(fx0, fx1, fy0, fy1, terrain)
    masts, mast_xy = _masts(yc, xs, ys, terrain)
    static += [fence, masts]
    stacks = _blocks(yc, xs, ys, terrain, r_box)
    return World(config=cfg, seed=seed, extent=(-hx, hx, -hy, hy), grid=grid, terrain=terrain, network=net,
                 clear=clear, ground_class=cls, ground_texture=ground_texture(grid, r_tex),
                 static_mesh=Mesh.concat(static), trees=_no_trees(), parking_xy=np.zeros((0, 2)),
                 parking_yaw=np.zeros(0), parking_z=np.zeros(0), lots=[], sites=[], buildings=footprints,
                 walls=walls, poles_xy=mast_xy, containers=stacks)
