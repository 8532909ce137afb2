"""`hyloc replay bag`: a bag replayed through the pipeline localises as its NCLT twin does (issue 10).

The tiny simulated world (`hyloc sim --preset tiny`, two 60-scan sessions): the NDT map from the training session,
the test session written as bags with rosbags itself (ROS 2 MCAP, ROS 2 SQLite3, ROS 1: the same scans, odometry and
ground truth). In process, the replayer's items of the bag and of the NCLT session go through the wire form into the
same filter (System 2 seeded from noisy ground truth) and give the same poses; on the bus, `hyloc replay bag
--lockstep` (without --gt) drives `hyloc mcl` to the poses the in-process filter gives on the NCLT session.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.geometry import Pose, matrix_to_euler, rotation_angle
from common.messages import Odometry, PointCloud, PoseEstimate, PoseStamped, ReplayStatus, decode_message
from common.nclt import NcltSession
from common.ndt_map import NdtMap, NdtMapConfig
from common.recording import read_recording
from common.rosbag_session import BagTopics, RosbagSession
from common.stamp_sync import OdometryBuffer
from services.demo.gt_seeder import NoisyGroundTruth
from services.mcl.core import Estimate, NdtMcl
from services.mcl.node import pose_matrix, seed_from_message
from services.mcl.node_config import MclServiceConfig
from services.replayer.bag_source import BagSource, plan_ground_truth
from services.replayer.core import ReplayTimingConfig, Timeline
from services.replayer.kidnap import kidnapped_sequence
from services.replayer.nclt_source import NcltSource
from tests.support.procs import Proc, free_port, hyloc, router
from tests.support.rosbag_twin import GT, ODOM, POINTS, STORAGES, bag_path, write_twin

pytestmark = pytest.mark.integration
TRAIN, TEST = "2012-01-08", "2012-02-12"
RNG_SEED = 7
TOPICS = BagTopics(POINTS, ODOM, GT)


@dataclass
class World:
    nclt: Path
    map_path: Path
    bags: dict[str, Path]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    from services.map.__main__ import build_map

    base = tmp_path_factory.mktemp("replay_bag")
    root = base / "nclt"
    (base / "sim.json").write_text(json.dumps({"route": {"scans_per_session": [60, 60]}}))
    subprocess.run([sys.executable, "-m", "services.sim", "--preset", "tiny", "--out", str(root), "--config",
                    str(base / "sim.json"), "--no-progress", "--sessions", TRAIN, TEST],
                   check=True, capture_output=True, timeout=300)
    split = base / "split.json"
    split.write_text(json.dumps({"name": "bag-twin", "train": [TRAIN], "test": [TEST]}))
    map_path = build_map(root, str(split), NdtMapConfig(), progress=False).save(base / "map.npz")
    session = NcltSession.open(root, TEST)
    return World(root, map_path, {st: write_twin(session, bag_path(base, st), st) for st in STORAGES})


def run_pipeline(source: NcltSource, ndt_map: NdtMap) -> dict[int, tuple[Estimate, np.ndarray]]:
    """What the bus would carry, in process: every item built and sent through its wire form, odometry paired with
    each scan by stamp (as the nodes do), System 2 in `fixed` mode seeded from noisy ground truth."""
    cfg = MclServiceConfig.model_validate({}).filter
    cfg.init = "fixed"
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(RNG_SEED))
    seeder = NoisyGroundTruth(ndt_map.world_id, sigma_xy_m=3.0)
    odom = OdometryBuffer(capacity=1 << 16)
    gt: dict[int, np.ndarray] = {}
    out = {}
    for s in Timeline(source, ReplayTimingConfig(rate=None)):
        msg = decode_message(s.item.build(s.shift_ns, s.pass_index).encode())  # type: ignore[misc]
        if isinstance(msg, Odometry):
            odom.add(msg.stamp_ns, msg.T_odom_base.matrix())
        elif isinstance(msg, PoseStamped):
            gt[msg.stamp_ns] = msg.T_map_base.matrix()
        elif isinstance(msg, PointCloud):
            T_odom = odom.at(msg.stamp_ns)
            assert T_odom is not None
            seed = seed_from_message(seeder.seed_for(msg.stamp_ns, gt[msg.stamp_ns]))
            out[msg.stamp_ns] = (mcl.update(msg.points, msg.stamp_ns, T_odom, seed), gt[msg.stamp_ns])
    return out


def assert_same_poses(got: dict[int, tuple[Estimate, np.ndarray]], ref: dict[int, tuple[Estimate, np.ndarray]]
                      ) -> None:
    assert sorted(got) == sorted(ref) and len(ref) == 60
    for t, (e, _) in ref.items():
        b = got[t][0]
        assert b.status == e.status, t
        if e.T_map_base is None:
            assert b.T_map_base is None
            continue
        assert b.T_map_base is not None
        assert np.linalg.norm(b.T_map_base[:3, 3] - e.T_map_base[:3, 3]) < 1e-3
        assert np.degrees(rotation_angle(b.T_map_base[:3, :3], e.T_map_base[:3, :3])) < 0.01


@pytest.mark.parametrize("storage", STORAGES)
def test_bag_replay_localises_as_its_nclt_twin(world: World, storage: str) -> None:
    ndt_map = NdtMap.load(world.map_path)
    session = NcltSession.open(world.nclt, TEST)
    bag = RosbagSession(world.bags[storage], TOPICS)
    nclt_items, bag_items = list(NcltSource(session)()), list(BagSource(bag)())
    assert [(i.key, i.t_ns, i.is_scan) for i in bag_items] == [(i.key, i.t_ns, i.is_scan) for i in nclt_items]
    ref = run_pipeline(NcltSource(session), ndt_map)
    got = run_pipeline(BagSource(RosbagSession(world.bags[storage], TOPICS)), ndt_map)
    assert_same_poses(got, ref)
    # and it does localise (from 3 m seeds), so the equality says something
    good = [np.linalg.norm(e.T_map_base[:3, 3] - g[:3, 3]) < 0.75 for e, g in got.values()
            if e.status == "localised" and e.T_map_base is not None]
    assert sum(good) >= 15 and np.mean(good) > 0.9


def test_kidnapped_bag_replay_plays_the_nclt_plan(world: World) -> None:
    session = NcltSession.open(world.nclt, TEST)
    bag = RosbagSession(world.bags["ros1"], TOPICS)
    kw = {"at_to_s": [(3.0, 7.0)], "every_s": None, "min_jump_s": 1.0, "seed": 0}
    p_nclt = kidnapped_sequence(session.stamps_ns, session.T_odom_base, session.T_map_base, **kw)  # type: ignore[arg-type]
    p_bag = kidnapped_sequence(bag.stamps_ns, bag.T_odom_base, plan_ground_truth(bag), **kw)  # type: ignore[arg-type]
    assert len(p_bag.jumps) == 1
    a, b = list(NcltSource(session, plan=p_nclt)()), list(BagSource(bag, plan=p_bag)())
    assert [(i.key, i.t_ns, i.event) for i in b] == [(i.key, i.t_ns, i.event) for i in a]
    for x, y in zip(a, b, strict=True):
        if x.key.endswith("/odom"):
            mx, my = x.build(0, 0), y.build(0, 0)  # type: ignore[misc]
            np.testing.assert_allclose(my.T_odom_base.matrix(), mx.T_odom_base.matrix(), atol=1e-9)


def test_replay_bag_lockstep_on_the_bus_gives_the_nclt_poses(world: World, tmp_path: Path) -> None:
    """Router, recorder, `hyloc mcl --init pose` and `hyloc replay bag --lockstep` (no --gt: nothing on
    ground_truth); the recorded poses equal the in-process filter's on the NCLT twin within 1 mm and 0.01°."""
    session = NcltSession.open(world.nclt, TEST)
    T0 = session.T_map_base[0]
    pose = [*T0[:3, 3].tolist(), float(matrix_to_euler(T0[:3, :3])[2])]
    out = tmp_path / "run.mcap"
    port = free_port()
    r = router(port)
    procs: list[Proc] = []
    try:
        rec = hyloc("record", "-o", str(out), "--keys", "hyloc/**", port=port)
        procs.append(rec)
        mcl = hyloc("mcl", "--map", str(world.map_path), "--init", "pose", "--seed", str(RNG_SEED),
                    "--pose", ",".join(repr(v) for v in pose), port=port)
        procs.append(mcl)
        rec.wait_for("recorder: recording")
        mcl.wait_for("mcl: init", timeout=60)
        rep = hyloc("replay", "bag", str(world.bags["mcap"]), "--points", POINTS, "--odom", ODOM, "--lockstep",
                    "--no-progress", port=port)
        assert rep.wait(240) == 0, rep.output()
        assert "lockstep: no mcl/pose" not in rep.output() and "ground truth none" in rep.output(), rep.output()
        time.sleep(0.3)
        for proc in reversed(procs):
            assert proc.stop(signal.SIGINT) == 0, proc.output()[-2000:]
    finally:
        for proc in procs:
            proc.kill()
        r.stop()
    msgs = [(m.key, decode_message(m.payload)) for m in read_recording(out)]
    assert not [k for k, _ in msgs if k.endswith("/ground_truth")]
    statuses = [d for _, d in msgs if isinstance(d, ReplayStatus)]
    assert statuses and statuses[-1].source == "bag" and statuses[-1].state == "finished"
    poses = [d for _, d in msgs if isinstance(d, PoseEstimate)]
    assert [p.source_stamp_ns for p in poses] == session.stamps_ns.tolist()  # one per scan, in order
    cfg = MclServiceConfig.model_validate({}).filter
    cfg.init = "pose"
    ref = NdtMcl(NdtMap.load(world.map_path), cfg, np.random.default_rng(RNG_SEED))
    ref.initialise_pose(pose_matrix(pose))
    localised = 0
    for i, p in enumerate(poses):
        e = ref.update(session.scan(i).points_base, int(session.stamps_ns[i]),
                       Pose.from_matrix(session.T_odom_base[i]).matrix())
        assert p.status == e.status
        if e.T_map_base is None:
            assert p.T_map_base is None
            continue
        assert p.T_map_base is not None
        T = p.T_map_base.matrix()
        assert np.linalg.norm(T[:3, 3] - e.T_map_base[:3, 3]) < 1e-3
        assert np.degrees(rotation_angle(T[:3, :3], e.T_map_base[:3, :3])) < 0.01
        localised += int(p.status == "localised" and np.linalg.norm(T[:3, 3] - session.T_map_base[i, :3, 3]) < 0.75)
    assert localised >= 20
