"""Map places (services/gp/map_places.py): the coarse all-places match against the general one, the search's
refinement, places found and turned on the tiny simulated world where no bank frame is near, the verified seed
proposing a place only the map has, the places in the model file (round trip, refused when malformed) and
`hyloc gp places` end to end."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from common.errors import ModelError
from common.geometry import quat_to_matrix
from common.gp_checkpoint import load_checkpoint, save_checkpoint
from common.nclt import NcltSession
from common.ndt_map import NdtLevel, NdtMap
from common.splits import load_split, world_id
from services.bev.config import BevConfig
from services.bev.core import BevAccumulator
from services.gp.__main__ import main as gp_main
from services.gp.map_places import (
    CLEAR_RADIUS_M,
    GROUND_FROM_M,
    NEAR_CELLS_M,
    GpPlacesConfig,
    MapPlaces,
    MapRenderer,
    add_map_places,
    build_map_places,
    open_ground,
    place_positions,
    pool_descriptors,
)
from services.gp.multimodal import MultimodalConfig, PlaceBank, add_place_bank, load_model_and_bank, seed_components
from services.gp.polar import PolarGrid, best_matches
from tests.mcl_fixtures import SIM_TEST, SIM_TRAIN, TinySim, make_tiny_sim, sim_available
from tests.test_gp_serve import created_model
from tests.test_gp_synth import pose, render_at, world_points

torch.set_num_threads(1)
ID_QUAT = np.array([0.0, 0.0, 0.0, 1.0])
#: the tiny world's BEV for these tests: 80 m at 0.5 m (the tests' 40 m BEV at 1 m/px is too coarse to place)
BEV80 = BevConfig(size_m=80.0, resolution_m=0.5, z_min_m=-1.0, z_max_m=7.0, min_range_m=0.0, max_range_m=40.0, k=5)
GRID80 = PolarGrid(BEV80.pixels, BEV80.resolution_m, 20, 60, 40.0)


def random_descriptors(rng: np.random.Generator, n: int, rings: int = 12, sectors: int = 36) -> np.ndarray:
    d = (rng.integers(1, 256, (n, rings, sectors)) * (rng.random((n, rings, sectors)) < 0.4)).astype(np.uint8)
    d[:, :, rng.random(sectors) < 0.2] = 0  # some empty columns, as behind a wall
    return d


def yaw_of(q: np.ndarray) -> float:
    R = quat_to_matrix(q)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def test_pooling_keeps_the_highest_of_each_2x2() -> None:
    rng = np.random.default_rng(0)
    d = rng.integers(0, 256, (3, 7, 10)).astype(np.uint8)  # an odd ring count: the last ring is dropped
    want = np.zeros((3, 3, 5), np.uint8)
    for n in range(3):
        for r in range(3):
            for s in range(5):
                want[n, r, s] = d[n, 2 * r:2 * r + 2, 2 * s:2 * s + 2].max()
    np.testing.assert_array_equal(pool_descriptors(d), want)


def test_the_coarse_match_of_every_place_equals_best_matches_of_the_pooled_descriptors() -> None:
    """The batched-matmul layout gives the general match's distances (services.gp.polar.best_matches) of the
    pooled descriptors, to float32 precision, for every place at once; a query of another grid is refused."""
    rng = np.random.default_rng(1)
    polar = random_descriptors(rng, 300)
    places = MapPlaces(rng.normal(size=(300, 3)), polar)
    for query in (random_descriptors(rng, 1)[0], np.roll(polar[17], 8, axis=1), np.zeros((12, 36), np.uint8)):
        want, _ = best_matches(pool_descriptors(query), pool_descriptors(polar))
        np.testing.assert_allclose(places.coarse_distances(query), want, rtol=0, atol=2e-6)
    assert places.coarse_distances(np.roll(polar[17], 8, axis=1))[17] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="12 rings × 36 sectors"):
        places.coarse_distances(polar[0][:, :30])


def test_search_refines_the_coarse_best_at_full_resolution() -> None:
    """search(q, k): the k places best at half resolution, ordered by their full-resolution match, whose
    distance and heading are best_matches' own; k past the places gives all of them."""
    rng = np.random.default_rng(2)
    polar = random_descriptors(rng, 200)
    places = MapPlaces(rng.normal(size=(200, 3)), polar)
    query = np.roll(polar[42], -5, axis=1)  # place 42 seen turned by five sectors: 50° counter-clockwise
    idx, match, yaw = places.search(query, 12)
    coarse = places.coarse_distances(query)
    assert set(idx.tolist()) == set(np.argsort(coarse, kind="stable")[:12].tolist())
    want_d, want_yaw = best_matches(query, polar[idx])
    np.testing.assert_allclose(match, want_d, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(yaw, want_yaw)
    assert np.all(np.diff(match) >= 0) and idx[0] == 42 and match[0] == pytest.approx(0.0, abs=1e-6)
    assert math.degrees(yaw[0]) == pytest.approx(50.0)
    assert sorted(places.search(query, 10_000)[0].tolist()) == list(range(200))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    if not sim_available():
        pytest.skip("hyloc sim is not installed")
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


def live_bev(session: NcltSession, i: int, cfg: BevConfig) -> np.ndarray:
    """The accumulator's BEV of scans i-k+1..i of a session, as `hyloc bev` renders it."""
    acc = BevAccumulator(cfg)
    img = None
    for k in range(i - cfg.k + 1, i + 1):
        img = acc.update(int(session.stamps_ns[k]), np.asarray(session.scan(k).points_base, np.float32),
                         session.T_odom_base[k]).image
    assert img is not None
    return img


def test_the_map_places_a_robot_where_no_bank_frame_is(tiny: TinySim) -> None:
    """On the tiny simulated world, a bank of the southern half (x below its median) of one training session,
    map places from the map of all four: for every 10th test-session frame at least 8 m from every bank frame,
    the live BEV's best map place is within 3 m of the truth and its heading within a sector (6°) of the
    truth's. Measured with the default ground fill: 25 of 26 frames within 3 m (24 without the fill; 26 with the
    places on observed ground only, fewer competitors), heading errors at most 3.5°. The places lie on open
    ground, none nearer than min_bank_m to the bank, one per spacing block."""
    ndt_map = NdtMap.load(tiny.map_path)
    train = NcltSession.open(str(tiny.root), SIM_TRAIN[0])
    route = train.T_map_base[:, :3, 3]
    bank_positions = route[route[:, 0] < np.median(route[:, 0])]
    places, h = build_map_places(ndt_map, bank_positions, BEV80, GRID80, 3.0, 4.0,
                                 ground_fill_m=GpPlacesConfig().ground_fill_m)
    assert places is not None and len(places) > 200
    assert h == pytest.approx(0.35, abs=0.1)  # the simulator's body_height_m, found from the map alone
    d_bank, _ = cKDTree(bank_positions[:, :2]).query(places.positions[:, :2])
    assert d_bank.min() >= 4.0
    blocks = np.floor(places.positions[:, :2] / 3.0).astype(np.int64)
    assert len(np.unique(blocks, axis=0)) == len(places)

    test = NcltSession.open(str(tiny.root), SIM_TEST[0])
    tree = cKDTree(bank_positions[:, :2])
    off, yaw_err = [], []
    for i in range(BEV80.k, len(test.stamps_ns), 10):
        T = test.T_map_base[i]
        if tree.query(T[:2, 3])[0] < 8.0:
            continue
        idx, _, yaw = places.search(GRID80.descriptors(live_bev(test, i, BEV80)), 20)
        off.append(float(np.linalg.norm(places.positions[idx[0], :2] - T[:2, 3])))
        yaw_err.append(abs(math.degrees(math.remainder(yaw[0] - math.atan2(T[1, 0], T[0, 0]), 2 * math.pi))))
    assert len(off) >= 20
    assert np.mean(np.less(off, 3.0)) >= 0.9, off
    assert max(e for o, e in zip(off, yaw_err, strict=True) if o < 3.0) <= 6.0, yaw_err


def synthetic_map(cells: list[tuple[float, float, float, float]], explored: np.ndarray) -> NdtMap:
    """A one-level 1 m map of cells (x, y, z, std_z), each a voxel's mean with that vertical std."""
    c = np.array(cells, np.float64)
    covs = np.zeros((len(c), 6))
    covs[:, 0] = covs[:, 3] = 0.08
    covs[:, 5] = c[:, 3] ** 2
    level = NdtLevel(1.0, np.floor(c[:, :3]).astype(np.int32), c[:, :3], covs, np.full(len(c), 20, np.int32))
    return NdtMap((level,), explored, "synthetic:world", {})


def test_open_ground_reaches_streets_the_map_never_saw_and_not_closed_rooms() -> None:
    """A strip of observed ground (y 0-10 m, x 0-60 m, z 0.2) the training drove along; a street north of it
    (x 41-49 m) that the map saw only as its two walls; a closed room (x 20-30 m, y 20-30 m) whose floor it
    never saw either. Open ground takes in the street, at the observed ground's level, and not the room (no way
    in), nor ground more than NEAR_CELLS_M from every cell, nor ground with no observed ground within
    GROUND_FROM_M."""
    cells = [(x + 0.5, y + 0.5, 0.2, 0.02) for x in range(60) for y in range(10)]
    for y in range(10, 40):  # the street's walls, 1 and 2 m high
        cells += [(x + 0.5, y + 0.5, z, 0.3) for x in (39, 51) for z in (1.0, 2.0)]
    for t in range(20, 31):  # the room's walls
        cells += [(a + 0.5, b + 0.5, z, 0.3) for a, b in ((t, 20), (t, 30), (20, t), (30, t)) for z in (1.0, 2.0)]
    explored = np.array([[x, 5.0, 0.55] for x in np.arange(2.0, 58.0, 1.0)])
    ground = open_ground(synthetic_map(cells, explored))
    x, y, z = ground.T
    street = (x > 41) & (x < 49) & (y > 10)
    assert np.all(np.abs(z - 0.2) < 1e-9)  # the unobserved street stands on the level seen beside it
    assert street.sum() >= 8 * 12 and y[street].max() <= 10 + GROUND_FROM_M + 1  # up to where that level is known
    assert not np.any((x > 20) & (x < 30) & (y > 20) & (y < 30))  # the closed room
    assert x.max() <= 60 + NEAR_CELLS_M + 1 and x.min() >= -NEAR_CELLS_M - 1
    # room for the robot: nothing within CLEAR_RADIUS_M of a wall
    walls = np.array([c[:2] for c in cells if c[2] > 0.5])
    assert cKDTree(walls).query(ground[:, :2])[0].min() > CLEAR_RADIUS_M - 0.75  # column centres vs cell means
    # and the places: one per block, away from the bank (here the explored line), on that ground + base height
    places, h = place_positions(synthetic_map(cells, explored), explored, 3.0, 4.0)
    assert h == pytest.approx(0.35) and np.allclose(places[:, 2], 0.2 + h)
    assert cKDTree(explored[:, :2]).query(places[:, :2])[0].min() >= 4.0
    assert np.sum((places[:, 0] > 41) & (places[:, 0] < 49) & (places[:, 1] > 14)) >= 6


def test_a_render_stands_on_flat_ground_out_to_the_fill_range() -> None:
    """MapRenderer's ground fill: every pixel within ground_fill_m holds at least the ground's level (base
    height under base_link), the map's points stand on it (a pixel keeps its highest), nothing beyond."""
    cells = [(0.5, 0.5, 0.2, 0.02), (11.5, 0.5, 2.0, 0.02)]  # the wall 11 m ahead: ring 4
    ndt_map = synthetic_map(cells, np.array([[0.5, 0.5, 0.55]]))
    bev = BevConfig(size_m=40.0, resolution_m=0.5)
    render = MapRenderer(ndt_map, bev, PolarGrid(bev.pixels, 0.5, 8, 16, 20.0), ground_fill_m=12.0,
                         base_height_m=0.35)
    assert len(render.ground) == pytest.approx(np.pi * 12.0 ** 2 / 0.25, rel=0.02)
    assert np.abs(render.ground[:, :2]).max() < 12.0 and np.all(render.ground[:, 2] == -0.35)
    plain = MapRenderer(ndt_map, bev, PolarGrid(bev.pixels, 0.5, 8, 16, 20.0))
    assert len(plain.ground) == 0
    p = np.array([[0.5, 0.5, 0.55]])
    filled, bare = render.polar(p)[0], plain.polar(p)[0]
    ground_level = 1 + int((-0.35 - bev.z_min_m) * 254 / (bev.z_max_m - bev.z_min_m))
    assert np.all(filled[:4] >= ground_level)  # rings out to 10 m: all ground, at least
    assert filled[4].max() == bare[4].max() > ground_level  # the 2 m cell stands on it
    assert np.all(filled[5:][bare[5:] == 0] == 0)  # beyond 12.5 m: only what the map has


def test_a_verified_seed_proposes_a_place_only_the_map_has() -> None:
    """The bank holds two places B and C; the robot stands 0.4 m from A, turned 50° from the map's +x, which
    only a map place (rendered at A, heading 0) covers. Verified with the map places, the heaviest component is
    that place, turned to the query's heading within a sector; without them (or gated off by
    map_places_above over the bank's best match) it is not."""
    cfg_bev = BevConfig(size_m=80.0, resolution_m=0.5, z_min_m=-1.0, z_max_m=7.0, min_range_m=0.0, max_range_m=60.0)
    world = world_points(3, 240.0)
    grid = PolarGrid(cfg_bev.pixels, cfg_bev.resolution_m, 20, 60, 40.0)
    bank_poses = [pose(170.0, 60.0, -1.2), pose(120.0, 180.0, 2.4)]  # B, C
    map_positions = np.array([[60.0, 70.0, 0.0], [150.0, 120.0, 0.0], [90.0, 200.0, 0.0]])  # A and two others
    map_polar = grid.descriptors(np.stack([render_at(world, pose(x, y, 0.0), cfg_bev) for x, y, _ in map_positions]))
    places = MapPlaces(map_positions, map_polar)
    quats = np.array([[0.0, 0.0, math.sin(y / 2), math.cos(y / 2)] for y in (-1.2, 2.4)])
    bank = PlaceBank(np.array([[0.0, 0.0], [5.0, 0.0]], np.float32), np.array([T[:3, 3] for T in bank_poses]),
                     quats, grid.descriptors(np.stack([render_at(world, T, cfg_bev) for T in bank_poses])), 40.0,
                     places)
    query_polar = grid.descriptors(render_at(world, pose(60.3, 69.75, math.radians(50.0)), cfg_bev))
    far_gp = np.array([500.0, 500.0, 0.0])
    cfg = MultimodalConfig(verified_neighbours=2, ring_key_candidates=0, verified_gp_weight=0.1,
                           map_place_candidates=2)
    comps = seed_components(far_gp, np.ones(3), ID_QUAT, np.zeros(2, np.float32), bank, 3.0, cfg,
                            query_polar=query_polar)
    np.testing.assert_array_equal(comps[0].position, map_positions[0])
    assert comps[0].weight > 0.9
    np.testing.assert_allclose(comps[0].position_cov, np.eye(3) * cfg.bank_std_m ** 2)  # a retrieved place's
    assert abs(math.degrees(math.remainder(yaw_of(comps[0].quaternion) - math.radians(50.0), 2 * math.pi))) <= 6.0
    for off in (cfg.model_copy(update={"map_places": False}), cfg.model_copy(update={"map_places_above": 0.99})):
        without = seed_components(far_gp, np.ones(3), ID_QUAT, np.zeros(2, np.float32), bank, 3.0, off,
                                  query_polar=query_polar)
        assert all(np.linalg.norm(c.position[:2] - map_positions[0, :2]) > 50.0 for c in without)


def test_the_places_round_trip_in_the_model_file_and_malformed_ones_are_refused(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(4)
    images = rng.integers(0, 255, (16, BEV80.pixels, BEV80.pixels), dtype=np.uint8)
    model = created_model(tmp_path / "m.pt", "world:1", BEV80, images)
    bank = PlaceBank(rng.normal(size=(16, 8)).astype(np.float32), rng.normal(size=(16, 3)), np.tile(ID_QUAT, (16, 1)),
                     GRID80.descriptors(images), 40.0)
    add_place_bank(model, bank, {"stride_m": 1.0})
    places = MapPlaces(rng.normal(size=(30, 3)), random_descriptors(rng, 30, 20, 60))
    add_map_places(str(model), places, {"spacing_m": 3.0})
    _, meta, back = load_model_and_bank(model)
    assert back is not None and back.map_places is not None
    np.testing.assert_array_equal(back.map_places.polar, places.polar)
    np.testing.assert_array_equal(back.map_places.positions, places.positions)
    assert meta["map_places"] == {"spacing_m": 3.0, "places": 30}
    meta, state = load_checkpoint(model)
    for bad, why in (({"polar": state["map_places"]["polar"].float()}, "uint8"),
                     ({"polar": state["map_places"]["polar"][:, :10]}, "rebuild them"),  # not the bank's grid
                     ({"positions": state["map_places"]["positions"][:-1]}, "expected positions"),
                     ({"positions": torch.full_like(state["map_places"]["positions"], float("nan"))}, "finite")):
        save_checkpoint(tmp_path / "bad.pt", meta, {**state, "map_places": {**state["map_places"], **bad}})
        with pytest.raises(ModelError, match=rf"bad\.pt: state\.map_places: .*{why}"):
            load_model_and_bank(tmp_path / "bad.pt")
    no_polar = {k: v for k, v in state["place_bank"].items() if not k.startswith("polar")}
    save_checkpoint(tmp_path / "bad.pt", meta, {**state, "place_bank": no_polar})
    with pytest.raises(ModelError, match=r"bad\.pt: state\.map_places: .*holds no polar descriptors"):
        load_model_and_bank(tmp_path / "bad.pt")
    # a new bank keeps the places but says they were built beside the old one
    with caplog.at_level(logging.WARNING, logger="hyloc.gp"):
        add_place_bank(model, bank, {"stride_m": 1.0})
    assert f"{model}: its map places were built beside its previous place bank" in caplog.text
    add_map_places(str(model), None, {})  # removed again
    _, meta, back = load_model_and_bank(model)
    assert back is not None and back.map_places is None and "map_places" not in meta


def test_gp_places_adds_them_to_a_model_of_the_maps_world(tiny: TinySim, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """`hyloc gp places` on the tiny world: the model file gains the places (away from its bank, their
    descriptors on the bank's grid) and says how they were built; another world's map, a model without a
    verified bank and missing flags are one-line errors (exit 1) naming what is wrong."""
    world = world_id(tiny.root, load_split(tiny.split))
    rng = np.random.default_rng(6)
    images = rng.integers(0, 255, (8, BEV80.pixels, BEV80.pixels), dtype=np.uint8)
    model = created_model(tmp_path / "tiny.pt", world, BEV80, images)
    route = NcltSession.open(str(tiny.root), SIM_TRAIN[0]).T_map_base[::30, :3, 3]
    n = len(route)
    add_place_bank(model, PlaceBank(rng.normal(size=(n, 8)).astype(np.float32), route, np.tile(ID_QUAT, (n, 1)),
                                    rng.integers(0, 255, (n, 20, 60)).astype(np.uint8), 40.0), {"stride_m": 1.0})
    out = tmp_path / "with_places.pt"
    assert gp_main(["places", "--model", str(model), "--map", str(tiny.map_path), "-o", str(out),
                    "--spacing-m", "4", "--no-progress"]) == 0
    assert f"map places of world {world}" in capsys.readouterr().out
    meta, _ = load_checkpoint(out)
    _, _, bank = load_model_and_bank(out)
    assert bank is not None and bank.map_places is not None and bank.map_places.polar.shape[1:] == (20, 60)
    assert meta["map_places"]["places"] == len(bank.map_places) and meta["map_places"]["spacing_m"] == 4.0
    assert cKDTree(route[:, :2]).query(bank.map_places.positions[:, :2])[0].min() >= 4.0
    assert "map_places" not in load_checkpoint(model)[0]  # -o leaves the input as it was
    # gp serve's start line says it serves them
    from services.gp.node import load_predictor, seed_kind
    from services.gp.serve import GpServeConfig

    assert seed_kind(load_predictor(GpServeConfig(model=str(out)))).endswith(f"and {len(bank.map_places)} map places")

    other = created_model(tmp_path / "other.pt", "another:world", BEV80, images)
    assert gp_main(["places", "--model", str(other), "--map", str(tiny.map_path), "--no-progress"]) == 1
    assert "no place bank" in capsys.readouterr().err
    add_place_bank(other, PlaceBank(rng.normal(size=(n, 8)).astype(np.float32), route, np.tile(ID_QUAT, (n, 1)),
                                    rng.integers(0, 255, (n, 20, 60)).astype(np.uint8), 40.0), {})
    assert gp_main(["places", "--model", str(other), "--map", str(tiny.map_path), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert str(tiny.map_path) in err and "another:world" in err
    assert gp_main(["places", "--model", str(other)]) == 1
    assert "--map MAP" in capsys.readouterr().err
    assert gp_main(["places", "--dump-config"]) == 0
    dumped = json.loads(capsys.readouterr().out)
    assert dumped["spacing_m"] == 3.0 and dumped["min_bank_m"] == 4.0

