"""Polar descriptors of BEVs (services/gp/polar.py) and the verified multimodal seed (services/gp/multimodal.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.errors import ModelError
from common.geometry import quat_to_matrix
from services.bev.config import BevConfig
from services.gp.multimodal import MultimodalConfig, PlaceBank, seed_components
from services.gp.polar import ColumnSpectra, PolarGrid, best_matches, shift_distances, shift_yaw
from tests.test_gp_synth import pose, render_at, world_points

ID_QUAT = np.array([0.0, 0.0, 0.0, 1.0])


def reference_descriptor(image: np.ndarray, resolution_m: float, rings: int, sectors: int,
                         range_m: float) -> np.ndarray:
    """The obvious loop: every pixel's centre in base_link (services/bev/render.py), its bin, the max level."""
    s = image.shape[0]
    out = np.zeros((rings, sectors), np.uint8)
    for i in range(s):
        for j in range(s):
            x, y = (s / 2 - i - 0.5) * resolution_m, (s / 2 - j - 0.5) * resolution_m
            r = math.hypot(x, y)
            if r >= range_m:
                continue
            a = math.atan2(y, x) % (2 * math.pi)
            ring, sector = int(r * rings / range_m), min(int(a * sectors / (2 * math.pi)), sectors - 1)
            out[ring, sector] = max(out[ring, sector], image[i, j])
    return out


@pytest.mark.parametrize("pixels,resolution,rings,sectors,range_m", [(60, 0.5, 20, 60, 15.0), (41, 1.3, 7, 13, 30.0),
                                                                      (16, 2.0, 3, 8, 40.0)])
def test_descriptors_equal_the_slow_reference(pixels: int, resolution: float, rings: int, sectors: int,
                                              range_m: float) -> None:
    rng = np.random.default_rng(pixels)
    images = (rng.integers(0, 256, (3, pixels, pixels)) * (rng.random((3, pixels, pixels)) < 0.3)).astype(np.uint8)
    grid = PolarGrid(pixels, resolution, rings, sectors, range_m)
    got = grid.descriptors(images)
    assert got.shape == (3, rings, sectors) and got.dtype == np.uint8
    for k in range(3):
        np.testing.assert_array_equal(got[k], reference_descriptor(images[k], resolution, rings, sectors, range_m))
    assert np.count_nonzero(got) > rings  # the test compared descriptors, not zeros
    with pytest.raises(ValueError, match="px"):
        grid.descriptors(images[:, 1:])


def test_a_bev_turned_a_quarter_is_the_column_shifted_descriptor() -> None:
    """np.rot90 shows the world turned +90° about the robot: the robot turned by -90°. Its descriptor is the
    original's columns moved by a quarter, and the best match's yaw says -90°."""
    rng = np.random.default_rng(1)
    image = (rng.integers(1, 256, (80, 80)) * (rng.random((80, 80)) < 0.2)).astype(np.uint8)
    grid = PolarGrid(80, 0.5, 16, 60, 20.0)
    desc, turned = grid.descriptors(image), grid.descriptors(np.rot90(image))
    np.testing.assert_array_equal(turned, np.roll(desc, 15, axis=1))
    d, yaw = best_matches(turned, desc[None])
    assert d[0] == pytest.approx(0.0, abs=1e-12) and yaw[0] == pytest.approx(-math.pi / 2)
    assert shift_distances(turned, desc[None]).shape == (1, 60)
    np.testing.assert_allclose(shift_yaw(np.array([0, 1, 30, 31, 59]), 60),
                               np.radians([0.0, 6.0, 180.0, -174.0, -6.0]))


def yaw_of(q: np.ndarray) -> float:
    R = quat_to_matrix(q)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def test_the_banks_kept_spectra_match_as_the_descriptors_do() -> None:
    """A bank keeps its frames' column spectra in complex64 so that a query transforms only itself: the
    distances stay within 1e-6 of the float64 ones, the best shifts are the same, and a query of another grid
    is refused."""
    rng = np.random.default_rng(7)
    m = 40
    polar = (rng.integers(1, 256, (m, 12, 36)) * (rng.random((m, 12, 36)) < 0.4)).astype(np.uint8)
    polar[3] = 0  # an empty frame: distance 1 at every shift
    bank = PlaceBank(rng.normal(size=(m, 4)).astype(np.float32), rng.normal(size=(m, 3)), np.tile(ID_QUAT, (m, 1)),
                     polar, 30.0)
    query = np.roll(polar[11], 5, axis=1)  # frame 11 seen turned by 5 sectors
    idx = np.array([0, 3, 11, 25, 39])
    want_d, want_yaw = best_matches(query, polar[idx])
    got_d, got_yaw = bank.verify(query, idx)
    np.testing.assert_allclose(got_d, want_d, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(got_yaw, want_yaw)
    assert got_d[2] == pytest.approx(0.0, abs=1e-6) and got_d[1] == 1.0
    np.testing.assert_allclose(shift_distances(query, ColumnSpectra.of(polar[idx])), shift_distances(query, polar[idx]),
                               rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="12 rings × 36 sectors"):
        shift_distances(query[:, :30], ColumnSpectra.of(polar[idx]))


def test_verification_puts_the_right_place_first_and_turns_it_to_the_query() -> None:
    """Three bank places rendered from one world; the query stands 0.4 m from place A, turned 50° from A's
    heading, but its feature is nearest place C's (a look-alike in feature space). Unverified, C is the heaviest
    component; verified by the BEVs' polar descriptors, A is, with the query's heading to within a sector."""
    cfg_bev = BevConfig(size_m=80.0, resolution_m=0.5, z_min_m=-1.0, z_max_m=7.0, min_range_m=0.0, max_range_m=60.0)
    world = world_points(3, 240.0)
    places = [pose(60.0, 70.0, 0.3), pose(170.0, 60.0, -1.2), pose(120.0, 180.0, 2.4)]  # A, B, C
    grid = PolarGrid(cfg_bev.pixels, cfg_bev.resolution_m, 20, 60, 40.0)
    polar = grid.descriptors(np.stack([render_at(world, T, cfg_bev) for T in places]))
    features = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]], np.float32)
    quats = np.array([[0.0, 0.0, math.sin(T_yaw / 2), math.cos(T_yaw / 2)] for T_yaw in (0.3, -1.2, 2.4)])
    positions = np.array([T[:3, 3] for T in places])
    bank = PlaceBank(features, positions, quats, polar, 40.0)
    T_query = places[0] @ pose(0.3, -0.25, math.radians(50.0))
    query_polar = grid.descriptors(render_at(world, T_query, cfg_bev))
    query_feature = np.array([0.5, 4.0], np.float32)  # nearest C, then A
    far_gp = np.array([500.0, 500.0, 0.0])  # the GP's mean: somewhere else entirely

    plain = seed_components(far_gp, np.ones(3), ID_QUAT, query_feature, bank, 3.0,
                            MultimodalConfig(verify=False, neighbours=3, ring_key_candidates=0, gp_weight=0.1))
    assert np.linalg.norm(plain[0].position - positions[2]) < 1e-9  # C, the feature's nearest

    comps = seed_components(far_gp, np.ones(3), ID_QUAT, query_feature, bank, 3.0,
                            MultimodalConfig(verified_neighbours=3, ring_key_candidates=0, verified_gp_weight=0.1),
                            query_polar=query_polar)
    assert np.linalg.norm(comps[0].position - positions[0]) < 1e-9 and comps[0].weight > 0.9
    yaw_err = (yaw_of(comps[0].quaternion) - (0.3 + math.radians(50.0)) + math.pi) % (2 * math.pi) - math.pi
    assert abs(math.degrees(yaw_err)) <= 6.0  # one sector
    # a GP mean that agrees (within the merge radius) adds its weight to A, not its position or its variance
    cfg = MultimodalConfig(verified_neighbours=3, ring_key_candidates=0)
    agreed = seed_components(positions[0] + [1.0, 0.5, 0.0], np.full(3, 30.0), ID_QUAT, query_feature, bank, 3.0,
                             cfg, query_polar=query_polar)
    apart = seed_components(far_gp, np.full(3, 30.0), ID_QUAT, query_feature, bank, 3.0, cfg, query_polar=query_polar)
    np.testing.assert_array_equal(agreed[0].position, positions[0])
    np.testing.assert_allclose(agreed[0].position_cov, np.eye(3) * cfg.bank_std_m ** 2)
    assert agreed[0].weight > apart[0].weight and len(agreed) == len(apart) - 1  # the GP's own component is gone
    # the ring keys find A too when the features propose only C
    ring_only = seed_components(far_gp, np.ones(3), ID_QUAT, query_feature, bank, 3.0,
                                MultimodalConfig(verified_neighbours=1, ring_key_candidates=1, verified_gp_weight=0.1),
                                query_polar=query_polar)
    assert np.linalg.norm(ring_only[0].position - positions[0]) < 1e-9
    # without a descriptor for the query the seed is the unverified one, whatever the config says
    unverified = seed_components(far_gp, np.ones(3), ID_QUAT, query_feature, bank, 3.0,
                                 MultimodalConfig(neighbours=3, ring_key_candidates=0, gp_weight=0.1))
    assert np.linalg.norm(unverified[0].position - positions[2]) < 1e-9


def test_the_polar_bank_round_trips_and_malformed_ones_are_refused() -> None:
    rng = np.random.default_rng(5)
    m = 6
    bank = PlaceBank(rng.normal(size=(m, 4)).astype(np.float32), rng.normal(size=(m, 3)), np.tile(ID_QUAT, (m, 1)),
                     rng.integers(0, 256, (m, 5, 12)).astype(np.uint8), 30.0)
    back = PlaceBank.from_state(bank.state(), "bank.pt", 4)
    assert back.polar is not None and bank.polar is not None
    np.testing.assert_array_equal(back.polar, bank.polar)
    assert back.polar_range_m == 30.0
    assert set(back.ring_nearest(bank.polar[2], 1).tolist()) == {2}
    state = bank.state()
    for bad in ({"polar": state["polar"].float()},  # not u8
                {"polar": state["polar"][:-1]},  # rows disagree with the features
                {"polar_range_m": torch.tensor(-1.0, dtype=torch.float64)}):
        with pytest.raises(ModelError, match=r"bank\.pt"):
            PlaceBank.from_state({**state, **bad}, "bank.pt", 4)
    no_polar = PlaceBank.from_state({k: v for k, v in state.items() if not k.startswith("polar")}, "bank.pt", 4)
    assert no_polar.polar is None and no_polar.polar_grid(40, 1.0) is None
