"""System 2 through real processes under `--lockstep` equals the in-process filter (issue 4).

Router, recorder, `hyloc mcl` and `hyloc replay nclt --lockstep` on a loopback bus; the recorded
`mcl/pose` of every scan must match an in-process NdtMcl fed the same scans, odometry and seeds with
the same random seed, to within 1 mm and 0.01°.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.geometry import Pose, matrix_to_euler, rotation_angle
from common.messages import PoseEstimate
from common.nclt import NcltSession
from common.ndt_map import NdtMap
from common.recording import read_recording
from services.demo.gt_seeder import NoisyGroundTruth
from services.mcl.core import NdtMcl
from services.mcl.node import pose_matrix
from services.mcl.node_config import MclServiceConfig
from tests.mcl_fixtures import SIM_TEST, TinySim, make_tiny_sim
from tests.support.procs import Proc, free_port, hyloc, router

pytestmark = pytest.mark.integration
SESSION = SIM_TEST[0]
END_S = 12.0  # ~60 scans: enough to converge from the seeds, short enough to stay quick
RNG_SEED = 7


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


def start_pose(session: NcltSession) -> list[float]:
    T = session.T_map_base[0]
    return [*T[:3, 3].tolist(), float(matrix_to_euler(T[:3, :3])[2])]


def run_on_bus(tiny: TinySim, out: Path, init: str, pose: list[float]) -> list[PoseEstimate]:
    port = free_port()
    r = router(port)
    procs: list[Proc] = []
    try:
        rec = hyloc("record", "-o", str(out), "--keys", "hyloc/*/mcl/pose", port=port)
        procs.append(rec)
        mcl_args = ["mcl", "--map", str(tiny.map_path), "--init", init, "--seed", str(RNG_SEED)]
        if init == "pose":
            mcl_args += ["--pose", ",".join(repr(v) for v in pose)]
        mcl = hyloc(*mcl_args, port=port)
        procs.append(mcl)
        if init == "fixed":
            wid = NdtMap.load(tiny.map_path).world_id
            seeder = Proc([sys.executable, "-m", "services.demo.gt_seeder", "--world-id", wid],
                          env={"HYLOC_CONNECT": f"tcp/127.0.0.1:{port}"}, name="gt_seeder")
            procs.append(seeder)
            seeder.wait_for("gt_seeder:")
        rec.wait_for("recorder: recording")
        mcl.wait_for("mcl: init", timeout=60)
        rep = hyloc("replay", "nclt", "--data", str(tiny.root), "--session", SESSION, "--end", str(END_S),
                    "--lockstep", "--no-progress", port=port)
        assert rep.wait(300) == 0, rep.output()
        assert "lockstep: no mcl/pose" not in rep.output(), rep.output()
        time.sleep(0.3)
        for p in reversed(procs):
            assert p.stop(signal.SIGINT) == 0, p.output()[-2000:]
        assert "scans without odometry" in mcl.output() and " 0 scans without odometry" in mcl.output()
    finally:
        for p in procs:
            p.kill()
        r.stop()
    return [PoseEstimate.decode(m.payload) for m in read_recording(out)]


def run_in_process(tiny: TinySim, init: str, pose: list[float], stamps: list[int]) -> dict[int, object]:
    """The same filter, fed exactly what the bus carried (poses through their wire form)."""
    cfg = MclServiceConfig()
    cfg.filter.init = init
    ndt_map = NdtMap.load(tiny.map_path)
    mcl = NdtMcl(ndt_map, cfg.filter, np.random.default_rng(RNG_SEED))
    if init == "pose":
        mcl.initialise_pose(pose_matrix(pose))
    seeder = NoisyGroundTruth(ndt_map.world_id)
    from services.mcl.node import seed_from_message
    session = NcltSession.open(tiny.root, SESSION)
    out = {}
    for i, t in enumerate(session.stamps_ns.tolist()):
        if t not in stamps:
            continue
        T_odom = Pose.from_matrix(session.T_odom_base[i]).matrix()
        seed = None
        if init == "fixed":
            T_gt = Pose.from_matrix(session.T_map_base[i]).matrix()
            seed = seed_from_message(seeder.seed_for(t, T_gt))
        out[t] = mcl.update(session.scan(i).points_base, t, T_odom, seed)
    return out


@pytest.mark.parametrize("init", ["pose", "fixed"])
def test_lockstep_replay_gives_the_in_process_poses(tiny: TinySim, tmp_path: Path, init: str) -> None:
    session = NcltSession.open(tiny.root, SESSION)
    pose = start_pose(session)
    bus_poses = run_on_bus(tiny, tmp_path / "poses.mcap", init, pose)
    n_expected = int(np.count_nonzero((session.stamps_ns - session.stamps_ns[0]) < END_S * 1e9))
    assert len(bus_poses) == n_expected  # one pose per scan, none lost, none twice
    stamps = [p.source_stamp_ns for p in bus_poses]
    ref = run_in_process(tiny, init, pose, stamps)
    assert sorted(ref) == sorted(stamps)
    localised = 0
    for p in bus_poses:
        e = ref[p.source_stamp_ns]
        assert p.status == e.status, p.source_stamp_ns
        if e.T_map_base is None:
            assert p.T_map_base is None
            continue
        assert p.T_map_base is not None
        T = p.T_map_base.matrix()
        assert np.linalg.norm(T[:3, 3] - e.T_map_base[:3, 3]) < 1e-3
        assert np.degrees(rotation_angle(T[:3, :3], e.T_map_base[:3, :3])) < 0.01
        localised += p.status == "localised"
    assert localised > 0, "the run never localised: the comparison would prove little"
