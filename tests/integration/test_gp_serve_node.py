"""`hyloc gp serve` as a real process (issue 8, "through processes"): `hyloc replay nclt --lockstep` ->
`hyloc bev` -> `hyloc gp serve` -> `hyloc mcl --init gp` on a loopback bus. One gp/seed per scan, each
equal (1e-5 m) to the in-process prediction: BevAccumulator on the same scans and odometry, then
SeedPredictor with the same model; mcl takes every seed (same world) and answers every scan, so
lockstep never times out. A garbage payload and a BEV of another geometry are counted, and the node
goes on. The model is a tiny untrained one made here, for the bev node's geometry
(the same BevConfig goes to both)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from common import topics
from common.bus import Bus, BusConfig, wait_for_subscribers
from common.geometry import Pose
from common.messages import BevImage, PoseSeed
from common.nclt import NcltSession
from common.splits import load_split, world_id
from services.bev.core import BevAccumulator
from services.gp.serve import SeedPredictor
from services.gp.train import load_model
from tests.support.handmade_nclt import write_session
from tests.support.procs import Proc, free_port, hyloc, router
from tests.test_gp_serve import created_model, map_of_world
from tests.test_gp_synth import BEV

pytestmark = pytest.mark.integration
DATE = "2012-02-12"  # a test session of the shipped paper split
N_SCANS = 20


def test_replay_bev_gp_serve_mcl_one_seed_per_scan_equal_to_in_process(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", DATE, n_scans=N_SCANS)
    world = world_id(root, load_split())
    session = NcltSession.open(root, DATE)
    # the reference BEVs as the bev node builds them (odometry through its wire form, a quaternion)
    acc = BevAccumulator(BEV)
    bevs = [(s.stamp_ns, acc.update(s.stamp_ns, s.points_base, Pose.from_matrix(s.T_odom_base).matrix()).image)
            for s in session.iter_scans()]
    model = created_model(tmp_path / "tiny.pt", world, BEV, np.stack([b for _, b in bevs]))
    map_path = map_of_world(world, tmp_path / "map.npz")
    bev_cfg = tmp_path / "bev.json"
    bev_cfg.write_text(json.dumps({"bev": json.loads(BEV.model_dump_json())}))

    port = free_port()
    r = router(port)
    procs: list[Proc] = []
    seeds: list[PoseSeed] = []
    try:
        mcl = hyloc("mcl", "--map", str(map_path), "--init", "gp", port=port)
        bev = hyloc("bev", "--config", str(bev_cfg), port=port)
        gp = hyloc("gp", "serve", "--model", str(model), "--map", str(map_path), port=port, name="gp serve")
        procs += [mcl, bev, gp]
        gp.wait_for("gp serve: model", timeout=120)
        bev.wait_for("bev: 40x40", timeout=120)
        mcl.wait_for("mcl: init", timeout=120)
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        with Bus("tester", conn, token=False, handle_signals=False) as bus:
            out = bus.subscribe(bus.key(topics.GP_SEED), capacity=1024)
            # bad input before the replay: a payload that does not decode and a BEV of another geometry;
            # both are counted and the node goes on
            pub = bus.publisher(bus.key(topics.BEV), block=True)
            assert wait_for_subscribers(bus, pub.key, 20)
            pub.put_raw(b"\x93garbage", "application/msgpack;BevImage/1")
            pub.publish(BevImage(stamp_ns=1, image=np.zeros((20, 20), np.uint8), resolution_m=2.0, size_m=40.0,
                                 z_min_m=BEV.z_min_m, z_max_m=BEV.z_max_m, n_scans=1, source_stamp_ns=1))
            time.sleep(0.5)  # the subscription reaches the router before the first seed
            rep = hyloc("replay", "nclt", "--data", str(root), "--session", DATE, "--lockstep",
                        "--lockstep-timeout", "20", "--no-progress", port=port)
            procs.append(rep)
            assert rep.wait(240) == 0, rep.output()
            time.sleep(0.5)
            seeds = [PoseSeed.decode(rec.payload) for rec in out.drain()]
        for p in (gp, bev, mcl):
            assert p.stop(signal.SIGINT) == 0, p.output()[-3000:]
    finally:
        for p in procs:
            p.kill()
        r.stop()

    assert "lockstep timeouts 0" in rep.output(), rep.output()
    assert [s.source_stamp_ns for s in seeds] == [t for t, _ in bevs], gp.output()[-3000:]
    assert f"{N_SCANS} seeds, 1 BEVs refused" in gp.output() and "bad 2" in gp.output(), gp.output()[-3000:]
    assert "BEV of scan 1: expected the model's BEV geometry 40x40 px" in gp.output(), gp.output()[-3000:]
    assert " 0 seeds of another world" in mcl.output(), mcl.output()[-3000:]
    assert f"{N_SCANS} updates" in mcl.output(), mcl.output()[-3000:]
    torch.set_num_threads(1)
    net, meta = load_model(model)
    sp = SeedPredictor(net, meta)
    for s, (t, image) in zip(seeds, bevs, strict=True):
        want = sp.predict(image, resolution_m=BEV.resolution_m, size_m=BEV.size_m, z_min_m=BEV.z_min_m,
                          z_max_m=BEV.z_max_m, source_stamp_ns=t)
        assert s.stamp_ns == t and s.world_id == world and s.latency_ms > 0
        np.testing.assert_allclose(s.position, want.position, rtol=0, atol=1e-5)
        np.testing.assert_allclose(s.position_cov, want.position_cov, rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(s.quaternion, want.quaternion, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(s.orientation_cov, want.orientation_cov)
    # the seeds follow the images (a constant would pass the equality trivially)
    assert np.ptp(np.stack([s.position for s in seeds]), axis=0).max() > 1e-3
