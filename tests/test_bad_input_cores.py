"""Semantic bad input on the services' cores (issue 11): NaN/inf points and poses, empty scans, duplicated and
out-of-order stamps, time jumps backwards — for bev (BevAccumulator and the nodes' OdometryBuffer), mcl (NdtMcl),
gp serve (SeedPredictor), status (RateTracker) and the recorder (RecorderCore). Each case is fed to the real core
and the documented behaviour is checked: rejected (and the state left as it was), or handled, and counted.

Real data: the committed regression recording tiny_pose.mcap (21 scans of the tiny world with odometry at every
scan stamp and ground truth), its map, and the committed System 1 model tiny_gp.pt.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from common.bus import Received
from common.errors import ModelError
from common.geometry import make_transform
from common.messages import Odometry, PointCloud, PoseStamped
from common.ndt_map import NdtMap
from common.recording import read_recording
from common.stamp_sync import OdometryBuffer
from services.bev.config import BevConfig
from services.bev.core import BevAccumulator, StaleScanError, crop_scan, render_bev
from services.gp.serve import SeedFields, SeedPredictor
from services.gp.train import load_model
from services.mcl.config import MclConfig
from services.mcl.core import BadInputError, NdtMcl
from services.mcl.core import StaleScanError as MclStaleScanError
from services.recorder.core import RecorderCore
from services.status.core import RateTracker

REG = Path(__file__).resolve().parents[1] / "recordings" / "regression"
S = 1_000_000_000


@dataclass(frozen=True)
class Drive:
    stamps: list[int]
    points: list[np.ndarray]  # (N, 3) f4 base_link
    T_odom: list[np.ndarray]  # (4, 4) at each scan stamp
    T_gt: list[np.ndarray]  # (4, 4) map pose at each scan stamp


@pytest.fixture(scope="module")
def drive() -> Drive:
    scans: dict[int, np.ndarray] = {}
    odom: dict[int, np.ndarray] = {}
    gt: dict[int, np.ndarray] = {}
    for m in read_recording(REG / "tiny_pose.mcap"):
        if m.key.endswith("/lidar/points"):
            pc = PointCloud.decode(m.payload)
            scans[pc.stamp_ns] = np.array(pc.points)
        elif m.key.endswith("/odom"):
            o = Odometry.decode(m.payload)
            odom[o.stamp_ns] = o.T_odom_base.matrix()
        elif m.key.endswith("/ground_truth"):
            g = PoseStamped.decode(m.payload)
            gt[g.stamp_ns] = g.T_map_base.matrix()
    stamps = sorted(scans)
    return Drive(stamps, [scans[t] for t in stamps], [odom[t] for t in stamps], [gt[t] for t in stamps])


@pytest.fixture(scope="module")
def ndt_map() -> NdtMap:
    return NdtMap.load(REG / "tiny_map.npz")


# ---------------------------------------------------------------- bev
BEV = BevConfig(size_m=40.0, resolution_m=1.0, z_min_m=-1.0, z_max_m=7.0, k=4)


def with_nonfinite(pts: np.ndarray, rng: np.random.Generator, share: float = 0.1) -> tuple[np.ndarray, int]:
    """`pts` with a share of extra rows with NaN / +inf / -inf in a coordinate, inserted at random places (the
    finite points keep their order), and how many."""
    n = int(share * len(pts))
    bad = rng.normal(0.0, 10.0, (n, 3)).astype(np.float32)
    bad[np.arange(n), rng.integers(0, 3, n)] = rng.choice([np.nan, np.inf, -np.inf], n)
    return np.insert(pts, np.sort(rng.integers(0, len(pts) + 1, n)), bad, axis=0), n


def test_bev_nonfinite_points_are_never_drawn_and_counted(drive: Drive) -> None:
    rng = np.random.default_rng(0)
    clean, dirty = BevAccumulator(BEV), BevAccumulator(BEV)
    n_bad = 0
    for t, pts, T in zip(drive.stamps[:6], drive.points[:6], drive.T_odom[:6], strict=True):
        noisy, n = with_nonfinite(pts, rng)
        n_bad += n
        np.testing.assert_array_equal(dirty.update(t, noisy, T).image, clean.update(t, pts, T).image)
    assert dirty.counters.nonfinite_points == n_bad > 0 and clean.counters.nonfinite_points == 0


def test_bev_empty_scans_take_their_slot_and_are_counted(drive: Drive) -> None:
    acc = BevAccumulator(BEV)
    t, T = drive.stamps, drive.T_odom
    acc.update(t[0], drive.points[0], T[0])
    acc.update(t[1], drive.points[1], T[1])
    all_nan = np.full((100, 3), np.nan, np.float32)
    for i, pts in ((2, np.zeros((0, 3), np.float32)), (3, all_nan)):
        res = acc.update(t[i], pts, T[i])
        assert not res.window_reset and res.n_scans == i + 1
    # the image is that of the two real scans, moved into the newest frame
    ref = BevAccumulator(BEV)
    ref.update(t[0], drive.points[0], T[0])
    want = ref.update(t[1], drive.points[1], T[1]).image
    moved = np.linalg.inv(T[3]) @ T[1]
    pts1 = crop_scan(drive.points[1], BEV) @ moved[:3, :3].T.astype(np.float32) + moved[:3, 3].astype(np.float32)
    assert np.count_nonzero(res.image) > 0 and res.image.shape == want.shape
    assert np.count_nonzero(render_bev(pts1, BEV)) <= np.count_nonzero(res.image)
    assert acc.counters.empty_scans == 2 and acc.counters.nonfinite_points == 100
    # after k more scans the empty ones have left the window
    for i in range(4, 8):
        res = acc.update(t[i], drive.points[i], T[i])
    assert res.n_scans == BEV.k


def test_bev_duplicate_and_out_of_order_scans_are_rejected_and_the_window_kept(drive: Drive) -> None:
    acc, ref = BevAccumulator(BEV), BevAccumulator(BEV)
    t, T, P = drive.stamps, drive.T_odom, drive.points
    for i in range(4):
        acc.update(t[i], P[i], T[i])
        ref.update(t[i], P[i], T[i])
    with pytest.raises(StaleScanError, match="duplicate"):
        acc.update(t[3], P[3], T[3])
    with pytest.raises(StaleScanError, match="out of order"):
        acc.update(t[2], P[2], T[2])
    with pytest.raises(StaleScanError, match="out of order"):
        acc.update(t[3] - int(0.5 * BEV.max_gap_s * S), P[5], T[5])
    assert acc.counters.stale_scans == 3 and acc.resets == 0
    got, want = acc.update(t[4], P[4], T[4]), ref.update(t[4], P[4], T[4])
    np.testing.assert_array_equal(got.image, want.image)
    assert got.n_scans == want.n_scans == 4 and not got.window_reset


def test_bev_a_time_jump_backwards_resets_the_window_like_a_gap(drive: Drive) -> None:
    acc = BevAccumulator(BEV)
    t, T, P = drive.stamps, drive.T_odom, drive.points
    for i in range(4):
        acc.update(t[i], P[i], T[i])
    back = t[3] - 30 * S  # a restarted replay: 30 s back, and odometry from another origin
    T_other = make_transform(np.eye(3), np.array([500.0, 0.0, 0.0])) @ T[4]
    res = acc.update(back, P[4], T_other)
    assert res.window_reset and res.n_scans == 1 and "time jump backwards of 30.000 s" in res.reset_reason
    np.testing.assert_array_equal(res.image, render_bev(crop_scan(P[4], BEV), BEV))
    assert acc.counters.time_jumps_back == 1 and acc.resets == 1
    step = np.linalg.inv(T[4]) @ T[5]
    assert acc.update(back + (t[5] - t[4]), P[5], T_other @ step).n_scans == 2  # the new timeline goes on


def test_bev_a_nonfinite_pose_resets_to_the_scan_alone(drive: Drive) -> None:
    acc = BevAccumulator(BEV)
    acc.update(drive.stamps[0], drive.points[0], drive.T_odom[0])
    res = acc.update(drive.stamps[1], drive.points[1], np.full((4, 4), np.inf))
    assert res.window_reset and res.n_scans == 1 and "non-finite" in res.reset_reason


def test_odometry_buffer_out_of_order_duplicates_and_a_jump_back() -> None:
    buf = OdometryBuffer()

    def pose(x: float) -> np.ndarray:
        return make_transform(np.eye(3), np.array([x, 0.0, 0.0]))
    for i in range(20):  # 100 Hz, x = i cm
        assert buf.add(10 * S + i * S // 100, pose(0.01 * i))
    assert not buf.add(10 * S + 5 * S // 100, pose(99.0))  # out of order (within the jump threshold)
    assert buf.add(10 * S + 19 * S // 100, pose(0.5))  # the same instant again: the newer sample wins
    assert buf.out_of_order == 1 and buf.time_jumps_back == 0
    at = buf.at(10 * S + 19 * S // 100)
    assert at is not None
    np.testing.assert_allclose(at[:3, 3], [0.5, 0, 0])
    # a restart 8 s back: the buffer starts again from the new timeline (not paired with the old one's poses)
    assert buf.add(2 * S, pose(-7.0)) and buf.add(2 * S + S // 100, pose(-7.5))
    assert buf.time_jumps_back == 1 and buf.newest_stamp() == 2 * S + S // 100
    at = buf.at(2 * S + S // 200)
    assert at is not None
    np.testing.assert_allclose(at[:3, 3], [-7.25, 0, 0])
    assert buf.at(10 * S) is None


# ---------------------------------------------------------------- mcl
def tracking_filter(ndt_map: NdtMap, drive: Drive, seed: int = 3) -> NdtMcl:
    mcl = NdtMcl(ndt_map, MclConfig(init="pose"), np.random.default_rng(seed))
    mcl.initialise_pose(drive.T_gt[0])
    return mcl


def position_error(T: np.ndarray | None, T_gt: np.ndarray) -> float:
    assert T is not None
    return float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))


def filter_state(mcl: NdtMcl) -> tuple[np.ndarray, ...]:
    return mcl.R.copy(), mcl.t.copy(), mcl.log_w.copy(), np.array([mcl.updates])


def test_mcl_stale_scans_and_bad_odometry_are_refused_and_leave_the_filter_as_it_was(ndt_map: NdtMap,
                                                                                     drive: Drive) -> None:
    mcl = tracking_filter(ndt_map, drive)
    t, T, P = drive.stamps, drive.T_odom, drive.points
    for i in range(3):
        mcl.update(P[i], t[i], T[i])
    before, rng_state = filter_state(mcl), copy.deepcopy(mcl.rng.bit_generator.state)
    for stamp, odo, kind in ((t[2], T[2], "duplicate"), (t[1], T[1], "out of order")):
        with pytest.raises(MclStaleScanError, match=kind):
            mcl.update(P[2], stamp, odo)
    for bad in (np.full((4, 4), np.nan), np.where(np.eye(4) > 0, np.inf, 0.0), np.eye(3)):
        with pytest.raises(BadInputError, match="odometry pose"):
            mcl.update(P[3], t[3], bad)
    for a, b in zip(before, filter_state(mcl), strict=True):
        np.testing.assert_array_equal(a, b)
    assert mcl.rng.bit_generator.state == rng_state
    assert (mcl.counters.stale_scans, mcl.counters.rejected_odometry) == (2, 3)
    est = mcl.update(P[3], t[3], T[3])  # and it goes on
    assert position_error(est.T_map_base, drive.T_gt[3]) < 0.5


def test_mcl_nonfinite_points_are_dropped_and_counted(ndt_map: NdtMap, drive: Drive) -> None:
    clean, dirty = tracking_filter(ndt_map, drive), tracking_filter(ndt_map, drive)
    rng = np.random.default_rng(1)
    n_bad = 0
    for i in range(5):
        noisy, n = with_nonfinite(drive.points[i], rng)
        n_bad += n
        a = clean.update(drive.points[i], drive.stamps[i], drive.T_odom[i])
        b = dirty.update(noisy, drive.stamps[i], drive.T_odom[i])
        # the same cells from the finite points: the same filter, bit for bit
        assert (a.status, a.n_scan_cells) == (b.status, b.n_scan_cells)
        np.testing.assert_array_equal(a.T_map_base, b.T_map_base)
    assert dirty.counters.nonfinite_points == n_bad > 0 and clean.counters.nonfinite_points == 0


def test_mcl_empty_scans_only_predict_and_do_not_lose_the_lock(ndt_map: NdtMap, drive: Drive) -> None:
    mcl = tracking_filter(ndt_map, drive)
    t, T, P = drive.stamps, drive.T_odom, drive.points
    for i in range(6):
        est = mcl.update(P[i], t[i], T[i])
    status = est.status
    assert status == "localised"
    empties = (np.zeros((0, 3), np.float32), np.full((500, 3), np.nan, np.float32),
               np.full((50, 3), 1e6, np.float32))  # nothing, nothing finite, nothing in range
    for k in range(6, 12):  # more empty scans in a row than lost_patience
        n_before = mcl.n_particles
        est = mcl.update(empties[k % 3], t[k], T[k])
        assert est.n_scan_cells == 0 and not est.resampled and est.n_seeds == 0 and est.score == 0.0
        assert est.status == status and est.n_particles == n_before
        # carried by odometry alone, the estimate still follows the robot
        assert position_error(est.T_map_base, drive.T_gt[k]) < 1.0
    assert mcl.counters.empty_scans == 6
    for k in range(12, len(t)):
        est = mcl.update(P[k], t[k], T[k])
    assert position_error(est.T_map_base, drive.T_gt[-1]) < 0.5


def test_mcl_an_empty_scan_before_any_particle_is_initialising(ndt_map: NdtMap, drive: Drive) -> None:
    mcl = NdtMcl(ndt_map, MclConfig(init="gp"), np.random.default_rng(0))
    est = mcl.update(np.zeros((0, 3), np.float32), drive.stamps[0], drive.T_odom[0])
    assert est.status == "initialising" and est.T_map_base is None and mcl.counters.empty_scans == 1


def test_mcl_a_time_jump_backwards_applies_no_motion_from_the_other_timeline(ndt_map: NdtMap,
                                                                            drive: Drive) -> None:
    mcl = tracking_filter(ndt_map, drive)
    t, T, P = drive.stamps, drive.T_odom, drive.points
    for i in range(6):
        mcl.update(P[i], t[i], T[i])
    # the clock restarts 60 s back and odometry comes from another origin, 300 m away: the robot did not move so
    shift, X = 60 * S, make_transform(np.eye(3), np.array([300.0, -40.0, 0.0]))
    for k in range(6, len(t)):
        est = mcl.update(P[k], t[k] - shift, X @ T[k])
        assert position_error(est.T_map_base, drive.T_gt[k]) < 0.5, k
    assert mcl.counters.time_jumps_back == 1 and mcl.counters.stale_scans == 0


# ---------------------------------------------------------------- gp serve
@pytest.fixture(scope="module")
def predictor() -> SeedPredictor:
    torch.set_num_threads(1)
    net, meta = load_model(REG / "tiny_gp.pt")
    return SeedPredictor(net, meta, "tiny_gp.pt")


def predict(p: SeedPredictor, image: np.ndarray, stamp: int) -> SeedFields:
    g = p.geometry
    return p.predict(image, resolution_m=g.resolution_m, size_m=g.size_m, z_min_m=g.z_min_m, z_max_m=g.z_max_m,
                     source_stamp_ns=stamp)


def test_gp_serves_empty_and_duplicate_bevs_and_refuses_a_nonfinite_prediction(predictor: SeedPredictor) -> None:
    g = predictor.geometry
    empty = predict(predictor, np.zeros((g.pixels, g.pixels), np.uint8), 5)
    assert np.all(np.isfinite(empty.position)) and np.all(np.diag(empty.position_cov) > 0)
    image = np.random.default_rng(0).integers(0, 256, (g.pixels, g.pixels), dtype=np.uint8)
    a, b = predict(predictor, image, 7), predict(predictor, image, 7)  # a duplicate: the same seed again
    np.testing.assert_array_equal(a.position, b.position)
    a.message(1.0)  # a valid PoseSeed
    net, meta = load_model(REG / "tiny_gp.pt")
    with torch.no_grad():  # a network gone bad (NaN in the layers before the GP): its output is no seed
        for name, p in net.named_parameters():
            if name.startswith("mlp."):
                p.fill_(float("nan"))
    broken = SeedPredictor(net, meta, "tiny_gp.pt")
    with pytest.raises(ModelError, match="not a valid seed"):
        predict(broken, image, 9)
    with torch.no_grad():  # a quaternion branch that gives 0 (no rotation can be made of it)
        net2, _ = load_model(REG / "tiny_gp.pt")
        net2.quat_branch.weight.zero_()
        net2.quat_branch.bias.zero_()
    with pytest.raises(ModelError, match="quaternion norm 0"):
        predict(SeedPredictor(net2, meta, "tiny_gp.pt"), image, 9)


# ---------------------------------------------------------------- status and recorder
def test_status_counts_duplicates_restarts_and_losses_of_seq() -> None:
    tr = RateTracker(0)
    for seq in (0, 1, 2, 2, 5, 6, 0, 1, 1):  # dup, gap of 2, restart, dup
        tr.add("hyloc/r/odom", 10, seq)
    tr.add("hyloc/r/odom", 10, None)  # a bad header: still a message on the key
    (r,) = tr.report(S)
    assert (r.messages, r.lost, r.duplicates, r.restarts, r.last_seq) == (10, 2, 2, 1, 1)


def test_recorder_records_bad_payloads_byte_exact() -> None:
    class Sink:
        def __init__(self) -> None:
            self.rows: list[tuple[str, bytes, str, int]] = []

        def write(self, key: str, payload: bytes, encoding: str, log_time_ns: int) -> None:
            self.rows.append((key, payload, encoding, log_time_ns))

        def flush(self) -> None: ...
        def close(self) -> None: ...

    sink = Sink()
    core = RecorderCore(sink)
    bad = [b"", b"\x93garbage", b"\xc1" * 10, b"\xdb\xff\xff\xff\xff", bytes(range(256)) * 100]
    for i, p in enumerate(bad):
        core.on_sample(Received("hyloc/r/lidar/points", p, "application/msgpack;PointCloud/1", i))
    assert [r[1] for r in sink.rows] == bad and core.counts.recorded == len(bad)
