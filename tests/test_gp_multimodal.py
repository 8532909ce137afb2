"""The multimodal System 1 (services/gp/multimodal.py, issue 12): the place bank's retrieval against a brute-force
reference, components on a world with two look-alike places, the bank in the model file (round trip, covered by
the SHA-256, refused when malformed), and the seed it serves (PoseSeed version 2 through the wire)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common.errors import ModelError
from common.geometry import matrix_to_quat, quat_to_matrix
from common.gp_checkpoint import load_checkpoint, save_checkpoint
from common.messages import PoseSeed
from services.gp.multimodal import (
    MultimodalConfig,
    PlaceBank,
    _greedy_merge,
    add_place_bank,
    bank_rows,
    build_place_bank,
    load_model_and_bank,
    load_place_bank,
    seed_components,
)
from services.gp.serve import SeedPredictor, model_input
from services.gp.train import load_model
from tests.test_gp_serve import bev_of, train_tiny
from tests.test_gp_synth import BEV, pose

torch.set_num_threads(1)
ID_QUAT = np.array([0.0, 0.0, 0.0, 1.0])


def quats(yaws: np.ndarray) -> np.ndarray:
    return np.stack([matrix_to_quat(pose(0.0, 0.0, float(y))[:3, :3]) for y in yaws])


def test_nearest_equals_brute_force() -> None:
    rng = np.random.default_rng(0)
    bank = PlaceBank(rng.normal(size=(500, 16)).astype(np.float32), rng.normal(size=(500, 3)), quats(np.zeros(500)))
    for _ in range(20):
        f = rng.normal(size=16).astype(np.float32)
        idx, d = bank.nearest(f, 7)
        ref = np.linalg.norm(bank.features.astype(np.float64) - f, axis=1)
        np.testing.assert_array_equal(idx, np.argsort(ref, kind="stable")[:7])
        np.testing.assert_allclose(d, np.sort(ref)[:7], rtol=1e-4, atol=1e-4)
    idx, _ = bank.nearest(np.zeros(16, np.float32), 10_000)  # more than the bank: all of it
    assert sorted(idx.tolist()) == list(range(500))


def test_bank_rows_keep_one_frame_per_metre_or_turn() -> None:
    # session 0 drives 10 m at 0.25 m per frame, stands still 8 frames, turns on the spot by 6° per frame;
    # session 1 starts where session 0 ended (its first frame is always kept)
    drive = [pose(0.25 * i, 0.0, 0.0) for i in range(41)]
    still = [pose(10.0, 0.0, 0.0)] * 8
    turn = [pose(10.0, 0.0, np.radians(6.0 * (i + 1))) for i in range(9)]
    T = np.stack(drive + still + turn + [pose(10.0, 0.0, 0.0)])
    session = np.array([0] * (len(T) - 1) + [1])
    rows = bank_rows(T, session, stride_m=1.0, yaw_stride_deg=15.0)
    assert rows[:11].tolist() == list(range(0, 41, 4))  # every 4th while driving: 1 m apart
    n_drive_still = len(drive) + len(still)
    turned = [r for r in rows if n_drive_still <= r < len(T) - 1]
    assert turned == [n_drive_still + 2, n_drive_still + 5, n_drive_still + 8]  # every 15° of turning
    assert rows[-1] == len(T) - 1 and len(rows) == 11 + 3 + 1  # nothing while standing still


def look_alikes(n: int = 40, dim: int = 8, seed: int = 0) -> PlaceBank:
    """Two places 80 m apart whose frames have the same features (look-alikes), headings 0 and 90°, and
    filler places elsewhere with far-away features."""
    rng = np.random.default_rng(seed)
    f_place = rng.normal(size=dim)
    a = np.array([0.0, 0.0, 0.0]) + rng.normal(scale=0.5, size=(n, 3)) * [1, 1, 0]
    b = np.array([80.0, 0.0, 0.0]) + rng.normal(scale=0.5, size=(n, 3)) * [1, 1, 0]
    filler = rng.uniform(-200, 200, size=(200, 3)) * [1, 1, 0]
    feats = np.concatenate([f_place + rng.normal(scale=0.01, size=(n, dim)),
                            f_place + rng.normal(scale=0.01, size=(n, dim)),
                            f_place + 10 + rng.normal(size=(200, dim))]).astype(np.float32)
    yaw = np.concatenate([np.zeros(n), np.full(n, np.pi / 2), np.zeros(200)])
    return PlaceBank(feats, np.concatenate([a, b, filler]), quats(yaw))


def test_look_alike_places_become_two_components_and_the_gp_mean_a_third() -> None:
    bank = look_alikes()
    f = bank.features[0]
    gp_mean = np.array([40.0, 0.0, 0.0])  # the smooth regressor's "mean that is nowhere", between the two
    cfg = MultimodalConfig(neighbours=32, components=5)
    comps = seed_components(gp_mean, np.array([9.0, 9.0, 1.0]), ID_QUAT, f, bank, 1.0, cfg)
    assert abs(sum(c.weight for c in comps) - 1) < 1e-12 and len(comps) == 3
    assert [c.weight for c in comps] == sorted((c.weight for c in comps), reverse=True)
    places = sorted(comps[:2], key=lambda c: c.position[0])
    assert np.linalg.norm(places[0].position[:2]) < 1.0 and np.linalg.norm(places[1].position[:2] - [80, 0]) < 1.0
    assert min(places[0].weight, places[1].weight) > 0.2  # the 32 nearest of 80 equals: both places get a share
    assert np.allclose(comps[2].position, gp_mean) and comps[2].weight < places[0].weight
    # each place keeps its bank frames' orientation (0° and 90°), not the quaternion branch's
    np.testing.assert_allclose(np.abs(places[0].quaternion), np.abs(quats(np.array([0.0]))[0]), atol=1e-9)
    np.testing.assert_allclose(np.abs(places[1].quaternion), np.abs(quats(np.array([np.pi / 2]))[0]), atol=1e-9)
    # the spread: the GP's variance for the GP's component, bank_std_m² for a place the bank found, each plus
    # its members' scatter (place a and b: 0.5 m of noise)
    np.testing.assert_allclose(comps[2].position_cov, np.diag([9.0, 9.0, 1.0]), atol=1e-9)
    for c in places:
        assert np.all(np.linalg.eigvalsh(c.position_cov) >= cfg.bank_std_m ** 2 - 1e-9)
        assert np.all(np.diag(c.position_cov)[:2] < cfg.bank_std_m ** 2 + 1.0)
    # K = 1: the heaviest only, weight 1; gp_weight 0: no GP component at all
    one = seed_components(gp_mean, np.ones(3), ID_QUAT, f, bank, 1.0, cfg.model_copy(update={"components": 1}))
    assert len(one) == 1 and one[0].weight == 1.0
    no_gp = seed_components(gp_mean, np.ones(3), ID_QUAT, f, bank, 1.0, cfg.model_copy(update={"gp_weight": 0.0}))
    assert len(no_gp) == 2 and all(np.linalg.norm(c.position - gp_mean) > 30 for c in no_gp)


def test_a_gp_mean_at_a_place_merges_with_it() -> None:
    bank = look_alikes()
    comps = seed_components(np.array([1.0, 0.5, 0.0]), np.ones(3), ID_QUAT, bank.features[0], bank, 1.0,
                            MultimodalConfig())
    assert len(comps) == 2
    a = min(comps, key=lambda c: np.linalg.norm(c.position))
    assert np.linalg.norm(a.position[:2]) < 1.0 and a.weight > 0.5  # the GP's weight joined place a's
    np.testing.assert_allclose(np.abs(a.quaternion), np.abs(quats(np.array([0.0]))[0]), atol=1e-9)


def test_the_greedy_merge_compares_with_the_running_mean() -> None:
    """Heaviest first; a candidate joins the first component whose weighted mean (not its first member) is
    within the radius: b joins a and moves the mean to x = 1, so c at x = 3.5 joins too (3.5 m from a itself),
    d at x = 5 is 4 m from the mean and starts its own."""
    pos = np.array([[0.0, 0, 0], [2.0, 0, 0], [3.5, 0, 0], [5.0, 0, 0]])
    w = np.array([1.0, 1.0, 0.5, 0.8])
    order = np.argsort(-w, kind="stable")  # a, b, d, c
    members, means, weight = _greedy_merge(pos, w, order, 3.0)
    assert members == [[0, 1, 2], [3]]
    np.testing.assert_allclose(means, [[(2.0 + 1.75) / 2.5, 0, 0], [5.0, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(weight, [2.5, 0.8])
    empty = _greedy_merge(pos, w, np.zeros(0, np.int64), 3.0)
    assert empty[0] == [] and empty[1].shape == (0, 3) and empty[2].shape == (0,)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, dict[str, Any], Any, Path]:
    return train_tiny(tmp_path_factory.mktemp("gp_multi") / "tiny.pt")


@pytest.fixture(scope="module")
def banked(trained: tuple[Any, dict[str, Any], Any, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    net, _, frames, path = trained
    out = tmp_path_factory.mktemp("bank") / "banked.pt"
    crop_px = int(load_model(path)[1]["config"]["crop_px"])
    add_place_bank(path, build_place_bank(net, frames, crop_px, BEV.resolution_m),
                   {"stride_m": 1.0, "yaw_stride_deg": 15.0}, out)
    return out


def test_the_bank_round_trips_in_the_model_file(trained: tuple[Any, dict[str, Any], Any, Path], banked: Path,
                                                tmp_path: Path) -> None:
    net, _, frames, path = trained
    assert load_place_bank(path, net.cfg.feature_dim) is None  # a model without one
    bank = load_place_bank(banked, net.cfg.feature_dim)
    assert bank is not None
    rows = bank_rows(frames.T_map_base, frames.session)
    np.testing.assert_array_equal(bank.positions, frames.T_map_base[rows, :3, 3])
    meta, state = load_checkpoint(banked)
    assert meta["place_bank"]["frames"] == len(rows) == len(bank)
    # the polar descriptors of the bank frames' own BEVs, on the grid a query of this geometry uses
    grid = bank.polar_grid(BEV.pixels, BEV.resolution_m)
    assert grid is not None and bank.polar is not None
    np.testing.assert_array_equal(bank.polar, grid.descriptors(frames.images[rows]))
    assert meta["place_bank"]["polar"] == {"rings": 20, "sectors": 60, "range_m": 50.0}
    # the network is untouched: the banked model predicts as the original
    net2, _ = load_model(banked)
    for a, b in zip(net.state_dict().values(), net2.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    # malformed banks are refused naming the file (after a correct re-hash: the checksum alone proves nothing)
    for bad in ({"features": state["place_bank"]["features"][:, :3]},  # another feature dimension
                {"positions": state["place_bank"]["positions"][:-1]},  # rows disagree
                {"features": torch.full_like(state["place_bank"]["features"], float("nan"))}):
        st = {**state, "place_bank": {**state["place_bank"], **bad}}
        p = tmp_path / "bad.pt"
        save_checkpoint(p, meta, st)
        with pytest.raises(ModelError, match=str(p)):
            load_place_bank(p, net.cfg.feature_dim)
    raw = bytearray(banked.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    (tmp_path / "flipped.pt").write_bytes(bytes(raw))
    with pytest.raises(ModelError):
        load_place_bank(tmp_path / "flipped.pt", net.cfg.feature_dim)


def test_model_and_bank_come_from_one_read(trained: tuple[Any, dict[str, Any], Any, Path], banked: Path,
                                           monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """load_model_and_bank = load_model + load_place_bank, with one read and one SHA-256 check of the file."""
    import common.gp_checkpoint as ckpt

    net, _, _, path = trained
    reads: list[str] = []
    real = ckpt.load_checkpoint

    def counted(p: Any) -> Any:
        reads.append(str(p))
        return real(p)

    monkeypatch.setattr(ckpt, "load_checkpoint", counted)
    net2, meta2, bank2 = load_model_and_bank(banked)
    assert reads == [str(banked)]
    net1, meta1 = load_model(banked)
    bank1 = load_place_bank(banked, net.cfg.feature_dim)
    assert meta1 == meta2 and bank1 is not None and bank2 is not None
    for a, b in zip(net1.state_dict().values(), net2.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(bank1.features, bank2.features)
    np.testing.assert_array_equal(bank1.positions, bank2.positions)
    assert load_model_and_bank(path)[2] is None  # a model without a bank
    raw = bytearray(banked.read_bytes())
    raw[len(raw) // 3] ^= 0x01
    (tmp_path / "flipped.pt").write_bytes(bytes(raw))
    with pytest.raises(ModelError, match=r"flipped\.pt"):
        load_model_and_bank(tmp_path / "flipped.pt")


def test_the_multimodal_seed_travels_as_poseseed_v2(trained: tuple[Any, dict[str, Any], Any, Path],
                                                    banked: Path) -> None:
    net, meta, frames, path = trained
    with pytest.raises(ModelError, match="place bank"):
        SeedPredictor(net, meta, str(path), multimodal=MultimodalConfig(), bank=None)
    bank = load_place_bank(banked, net.cfg.feature_dim)
    uni = SeedPredictor(net, meta, str(path))
    multi = SeedPredictor(net, meta, str(path), multimodal=MultimodalConfig(components=3), bank=bank)
    rows = bank_rows(frames.T_map_base, frames.session)
    assert bank is not None and len(rows) > 10
    for r in (0, len(rows) // 2, len(rows) - 1):
        i = int(rows[r])
        msg = bev_of(frames.images[i], 1000 + i)
        u, m = uni.predict_bev(msg), multi.predict_bev(msg)
        assert u.components == () and 1 <= len(m.components) <= 3
        seed = PoseSeed.decode(m.message(1.5).encode())
        assert seed.VERSION == 2 and len(seed.components) == len(m.components)
        np.testing.assert_allclose([c.weight for c in seed.components], [c.weight for c in m.components])
        np.testing.assert_array_equal(seed.position, m.components[0].position)
        # a bank frame's own BEV retrieves itself (feature distance 0), and its place is a component: the
        # weighted mean of the frames retrieved with it within the merge radius, a few metres at most
        f = net.predict(model_input(frames.images[i:i + 1], multi.crop_px), with_features=True).features
        assert f is not None
        np.testing.assert_allclose(f[0].numpy(), bank.features[r], rtol=1e-5, atol=1e-5)
        assert bank.nearest(f[0].numpy(), 1)[0][0] == r
        truth = frames.T_map_base[i, :3, 3]
        assert min(np.linalg.norm(c.position - truth) for c in m.components) < 3.0
        assert len(PoseSeed.decode(u.message(1.5).encode()).components) == 1


def test_a_turned_query_finds_the_street_driven_the_other_way() -> None:
    """Only the 180°-turned BEV matches (the look-alike places a, heading 0°, and b, heading 90°): the components
    are a and b with their headings turned half a turn (180° and 270°)."""
    bank = look_alikes()
    far = bank.features[0] + 100.0  # the plain BEV matches nothing in the bank
    cfg = MultimodalConfig(gp_weight=0.0)
    comps = seed_components(np.zeros(3), np.ones(3), ID_QUAT, far, bank, 1.0, cfg, turned_feature=bank.features[50])
    assert len(comps) == 2 and sum(c.weight for c in comps) > 0.999

    def yaw_deg(q: np.ndarray) -> float:
        R = quat_to_matrix(q)
        return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))

    for c in comps:
        at_b = np.linalg.norm(c.position[:2] - [80, 0]) < 1.0
        assert at_b or np.linalg.norm(c.position[:2]) < 1.0
        expected = -90.0 if at_b else 180.0
        assert abs((yaw_deg(c.quaternion) - expected + 180.0) % 360.0 - 180.0) < 1e-6
    plain = seed_components(np.zeros(3), np.ones(3), ID_QUAT, bank.features[50], bank, 1.0, cfg)
    for c in plain:  # the plain query: the bank frames' own headings
        expected = 90.0 if np.linalg.norm(c.position[:2] - [80, 0]) < 1.0 else 0.0
        assert abs(yaw_deg(c.quaternion) - expected) < 1e-6


def test_gp_serve_multimodal_loads_the_bank_or_refuses(trained: tuple[Any, dict[str, Any], Any, Path],
                                                       banked: Path) -> None:
    from services.gp.node import load_predictor
    from services.gp.serve import GpServeConfig

    pred = load_predictor(GpServeConfig(model=str(banked), multimodal=True))
    assert pred.bank is not None and pred.multimodal is not None and len(pred.bank) > 10
    assert load_predictor(GpServeConfig(model=str(banked), multimodal=False)).bank is None
    with pytest.raises(ModelError, match="hyloc gp bank"):
        load_predictor(GpServeConfig(model=str(trained[3]), multimodal=True))


def test_gp_serve_is_multimodal_by_default_where_the_bank_verifies(trained: tuple[Any, dict[str, Any], Any, Path],
                                                                   banked: Path, tmp_path: Path) -> None:
    """Null `multimodal` (the default): verified multimodal seeds where the bank holds polar descriptors, the
    GP's prediction alone for a model without a bank or with one from before the descriptors; the flags decide
    either way and the start line says which."""
    from services.gp.__main__ import build_parser
    from services.gp.node import load_predictor, seed_kind
    from services.gp.serve import GpServeConfig

    verified = load_predictor(GpServeConfig(model=str(banked)))
    assert verified.bank is not None and verified.polar_grid is not None
    assert seed_kind(verified).startswith("seeds: multimodal, verified")
    plain = load_predictor(GpServeConfig(model=str(trained[3])))  # no bank: no error, the GP alone
    assert plain.bank is None and seed_kind(plain) == "seeds: the GP's prediction"
    meta, state = load_checkpoint(banked)
    old_bank = {k: v for k, v in state["place_bank"].items() if not k.startswith("polar")}
    old = tmp_path / "old_bank.pt"
    save_checkpoint(old, meta, {**state, "place_bank": old_bank})
    assert load_predictor(GpServeConfig(model=str(old))).bank is None
    assert load_predictor(GpServeConfig(model=str(old), multimodal=True)).polar_grid is None  # asked: unverified
    parse = build_parser().parse_args
    assert parse(["serve", "--model", "m"]).multimodal is None
    assert parse(["serve", "--model", "m", "--multimodal"]).multimodal is True
    assert parse(["serve", "--model", "m", "--unimodal"]).multimodal is False


def test_a_bank_without_descriptors_serves_unverified_and_says_so(trained: tuple[Any, dict[str, Any], Any, Path],
                                                                  banked: Path,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    """A bank built before the polar descriptors still serves (feature weights), with a warning naming the model;
    the one `hyloc gp bank` builds today is verified, and a bank frame's own BEV verifies as that frame's place."""
    net, meta, frames, path = trained
    bank = load_place_bank(banked, net.cfg.feature_dim)
    assert bank is not None and bank.polar is not None
    old = PlaceBank(bank.features, bank.positions, bank.quaternions)
    caplog.set_level(logging.WARNING, logger="hyloc.gp")
    unverified = SeedPredictor(net, meta, str(path), multimodal=MultimodalConfig(), bank=old)
    assert unverified.polar_grid is None
    assert any("not verified" in r.getMessage() and str(path) in r.getMessage() for r in caplog.records)
    caplog.clear()
    verified = SeedPredictor(net, meta, str(path), multimodal=MultimodalConfig(), bank=bank)
    assert verified.polar_grid is not None and not caplog.records
    rows = bank_rows(frames.T_map_base, frames.session)
    for r in (1, len(rows) // 3, len(rows) - 2):
        i = int(rows[r])
        seed = verified.predict_bev(bev_of(frames.images[i], 1000 + i))
        assert len(unverified.predict_bev(bev_of(frames.images[i], 1000 + i)).components) >= 1
        # its own descriptor matches at distance 0 and heading 0: the heaviest place is this frame's, merged
        # with its neighbours a metre or two along the route
        assert np.linalg.norm(seed.components[0].position - frames.T_map_base[i, :3, 3]) < 2.0
        R = quat_to_matrix(seed.components[0].quaternion)
        R_true = frames.T_map_base[i, :3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R_true.T @ R) - 1) / 2, -1, 1))) < 1e-3


def test_verified_seeds_run_the_network_once_unless_told(trained: tuple[Any, dict[str, Any], Any, Path],
                                                         banked: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The ring keys and the heading-free match find a street driven the other way, so a verified seed needs no
    turned BEV (one image per forward pass); `verified_turned_query` brings it back, and an unverified seed
    keeps its turned query. With the turned query the seed is the same here: the bank frame's own BEV."""
    net, meta, frames, path = trained
    bank = load_place_bank(banked, net.cfg.feature_dim)
    assert bank is not None
    batches: list[int] = []
    predict = net.predict
    monkeypatch.setattr(net, "predict", lambda x, **kw: (batches.append(len(x)), predict(x, **kw))[1])
    bev = bev_of(frames.images[int(bank_rows(frames.T_map_base, frames.session)[2])], 7)
    plain = SeedPredictor(net, meta, str(path), multimodal=MultimodalConfig(), bank=bank).predict_bev(bev)
    turned = SeedPredictor(net, meta, str(path), multimodal=MultimodalConfig(verified_turned_query=True),
                           bank=bank).predict_bev(bev)
    SeedPredictor(net, meta, str(path), multimodal=MultimodalConfig(),
                  bank=PlaceBank(bank.features, bank.positions, bank.quaternions)).predict_bev(bev)
    assert batches == [1, 2, 2]
    np.testing.assert_allclose(plain.components[0].position, turned.components[0].position, atol=1e-9)
