"""The simulated campus: determinism, a static backbone, and what changes between sessions."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.config import config_for
from services.sim.core import Stream, plan_sessions, session_scene, stream
from services.sim.lidar import ray_pattern, simulate_scans
from services.sim.meshes import Kind, Mesh
from services.sim.sessions import all_specs, foliage_level, select_dates
from services.sim.world import Ground, World
from services.sim.worlds import generate_world

STATIC_KINDS = [Kind.GROUND, Kind.BUILDING, Kind.TRUNK, Kind.POLE, Kind.WALL]


@pytest.fixture(scope="module")
def tiny() -> tuple[World, dict]:
    cfg = config_for("tiny")
    world = generate_world(cfg.world, cfg.seed)
    return world, {"cfg": cfg, "specs": {s.date: s for s in all_specs()}}


def test_world_is_deterministic_and_seed_dependent(tiny: tuple[World, dict]) -> None:
    world, ctx = tiny
    again = generate_world(ctx["cfg"].world, ctx["cfg"].seed)
    for name in ("vertices", "triangles", "kind", "reflect", "opacity"):
        assert np.array_equal(getattr(world.static_mesh, name), getattr(again.static_mesh, name))
    other = generate_world(ctx["cfg"].world, ctx["cfg"].seed + 1)
    assert other.static_mesh.n_triangles != world.static_mesh.n_triangles or not np.array_equal(
        other.static_mesh.vertices, world.static_mesh.vertices)


def test_world_has_every_kind_of_object(tiny: tuple[World, dict]) -> None:
    world, _ = tiny
    kinds = set(np.unique(world.static_mesh.kind).tolist())
    assert {int(k) for k in STATIC_KINDS} <= kinds
    assert len(world.buildings) >= 5 and len(world.trees.xy) >= 3 and len(world.parking_xy) >= 1
    assert len(world.sites) == 1


def test_buildings_vary_in_footprint_and_height() -> None:
    cfg = config_for("small")
    world = generate_world(cfg.world, 3)
    size = np.array([b[2] for b in world.buildings])
    height = np.array([b[3] for b in world.buildings])
    area = size.prod(axis=1)
    assert len(world.buildings) > 40
    assert area.max() / area.min() > 8
    assert height.min() < 8 and height.max() > 16
    aspect = size.max(axis=1) / size.min(axis=1)
    assert aspect.max() > 2.0
    yaw = np.array([b[1] for b in world.buildings])
    assert np.any(np.abs(np.sin(2 * yaw)) > 0.3)  # some are not grid-aligned


def test_terrain_mesh_follows_the_relief(tiny: tuple[World, dict]) -> None:
    world, _ = tiny
    t = world.terrain
    rng = np.random.default_rng(0)
    xy = np.c_[rng.uniform(-40, 40, 500), rng.uniform(-40, 40, 500)]
    assert np.max(np.abs(t.grid_height(xy) - t.height(xy))) < 0.02
    n = t.normal(xy)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0) and np.all(n[:, 2] > 0.95)


def test_foliage_follows_the_seasons() -> None:
    assert foliage_level(15) < 0.01 and foliage_level(200) > 0.99 and foliage_level(340) < 0.01
    specs = {s.date: s for s in all_specs()}
    assert specs["2012-01-08"].foliage < 0.01 and specs["2012-08-20"].foliage > 0.99
    assert 0.1 < specs["2012-04-29"].foliage < 0.5 and 0.2 < specs["2012-10-28"].foliage < 0.7
    assert specs["2012-01-08"].snow and not specs["2012-08-20"].snow
    assert [s.role for s in specs.values()].count("train") == 8
    assert select_dates(None) == sorted(specs)


def test_sessions_differ_but_the_static_backbone_stays(tiny: tuple[World, dict]) -> None:
    world, ctx = tiny
    winter, summer = ctx["specs"]["2012-01-08"], ctx["specs"]["2012-08-20"]
    mw = world.session_mesh(winter, stream(0, Stream.CARS, winter.date_key))
    ms = world.session_mesh(summer, stream(0, Stream.CARS, summer.date_key))
    # Crowns: sparse twigs in winter, dense leaves in summer.
    cw = mw.opacity[mw.kind == Kind.CANOPY].astype(float)
    cs = ms.opacity[ms.kind == Kind.CANOPY].astype(float)
    assert len(cw) and cs.mean() > 3 * cw.mean()
    # Parked cars: another set of slots taken.
    cars_w, cars_s = _car_centres(mw), _car_centres(ms)
    assert len(cars_w) and len(cars_s)
    assert cars_w.shape != cars_s.shape or not np.array_equal(cars_w, cars_s)
    # ... while the static mesh is shared, untouched.
    assert world.static_mesh.n_triangles > 0 and not np.any(np.isin(mw.kind, [k.value for k in STATIC_KINDS]))
    # Construction: the site is active in August, not in January.
    assert not np.any(mw.kind == Kind.CONSTRUCTION) and np.any(ms.kind == Kind.CONSTRUCTION)
    # Snow makes the lawns brighter; paths stay the same.
    gw, gs = world.ground_reflectivity(winter), world.ground_reflectivity(summer)
    grass = world.ground_class == Ground.GRASS
    path = world.ground_class == Ground.CONCRETE
    assert gw[grass].mean() > gs[grass].mean() + 30
    assert np.array_equal(gw[path], gs[path])


def _car_centres(m: Mesh) -> np.ndarray:
    tri = m.triangles[m.kind == Kind.CAR]
    if len(tri) == 0:
        return np.zeros((0, 2))
    v = m.vertices[tri[:, 0]]
    return np.unique(np.round(v[:, :2], 0), axis=0)


def test_scans_of_the_same_pose_in_two_seasons(tiny: tuple[World, dict]) -> None:
    world, ctx = tiny
    cfg = ctx["cfg"]
    winter, summer = ctx["specs"]["2012-01-08"], ctx["specs"]["2012-08-20"]
    # A pose looking at trees: beside the first deciduous tree, 6 m off.
    t = world.trees
    i = int(np.flatnonzero(~t.conifer)[0])
    xy = t.xy[i] + [6.0, 0.0]
    T = np.eye(4)
    T[:2, 3] = xy
    T[2, 3] = float(world.terrain.height(xy[None])[0]) + 0.35
    pat = ray_pattern(1.0)
    out = {}
    for spec in (winter, summer):
        scene = session_scene(world, cfg, spec)
        out[spec.date] = simulate_scans(scene, T[None], pat, cfg.lidar, [np.random.default_rng(5)])[0]
    w, s = out[winter.date], out[summer.date]
    assert (s.kind == Kind.CANOPY).sum() > 2 * max((w.kind == Kind.CANOPY).sum(), 1)
    # Static structure: buildings are seen in both, about equally (leaves may hide some).
    bw, bs = (w.kind == Kind.BUILDING).sum(), (s.kind == Kind.BUILDING).sum()
    assert bw > 100 and bs > 0.5 * bw


def test_routes_are_planned_for_all_sessions_in_order() -> None:
    cfg = config_for("tiny")
    world = generate_world(cfg.world, cfg.seed)
    plans = plan_sessions(world, cfg)
    assert list(plans) == sorted(plans) and len(plans) == 16
    net = world.network
    train_driven = np.zeros(len(net.edges))
    for p in plans.values():
        if p.spec.role == "train":
            train_driven += p.edge_distance
            assert p.new_segment_m == 0.0
    for p in plans.values():
        if p.spec.role == "test":
            off = (p.edge_distance > 0.5) & (train_driven == 0) & ~net.held_out
            assert not np.any(off), f"{p.spec.date} drives edges training never drove"
