"""The `mcl/reset` queryable: an empty payload re-initialises globally, a PoseSeed there."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from common.bus import Bus, BusConfig
from common.messages import PoseSeed
from common.ndt_map import NdtMap
from services.mcl.node import MclNode
from services.mcl.node_config import MclServiceConfig
from tests.mcl_fixtures import TinySim, make_tiny_sim
from tests.support.procs import free_port, router

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


def query(bus: Bus, key: str, payload: bytes | None) -> list[tuple[bool, bytes]]:
    kwargs = {"payload": payload} if payload is not None else {}
    out = []
    for reply in bus.session.get(key, timeout=5.0, **kwargs):
        if reply.ok is not None:
            out.append((True, reply.ok.payload.to_bytes()))
        else:
            out.append((False, reply.err.payload.to_bytes()))
    return out


def test_reset_queryable_answers_and_reinitialises(tiny: TinySim) -> None:
    port = free_port()
    r = router(port)
    conn = BusConfig(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        cfg = MclServiceConfig(map=str(tiny.map_path), pose=[0.0, 0.0, 0.0, 0.0])
        cfg.filter.init = "pose"
        ndt_map = NdtMap.load(tiny.map_path)
        with Bus("mcl", conn, handle_signals=False) as mcl_bus, Bus("client", conn, token=False,
                                                                    handle_signals=False) as client:
            node = MclNode(mcl_bus, cfg, ndt_map)
            assert node.core.status == "localised"  # pose mode: the given start pose is trusted
            time.sleep(0.5)
            key = mcl_bus.key("mcl/reset")
            seed = PoseSeed(stamp_ns=1, source_stamp_ns=1, position=np.array([5.0, -3.0, 0.0]),
                            position_cov=np.eye(3) * 0.01, quaternion=np.array([0.0, 0.0, 0.0, 1.0]),
                            orientation_cov=np.eye(3) * 1e-4, world_id=ndt_map.world_id)
            replies = query(client, key, seed.encode())
            assert replies and replies[0][0] and msgpack.unpackb(replies[0][1]) == {"accepted": True, "reset": "seed"}
            node._apply_resets()
            assert node.core.status == "converging"
            np.testing.assert_allclose(node.core.t.mean(axis=0), [5.0, -3.0, 0.0], atol=0.05)
            assert node.core.n_particles == cfg.filter.n_sys1 + cfg.filter.n_sys2

            replies = query(client, key, None)
            assert msgpack.unpackb(replies[0][1]) == {"accepted": True, "reset": "global"}
            node._apply_resets()  # pose mode: back to the configured start pose
            np.testing.assert_allclose(node.core.t.mean(axis=0), [0.0, 0.0, 0.0], atol=0.05)

            replies = query(client, key, b"not a seed")
            assert replies and not replies[0][0] and b"PoseSeed" in replies[0][1]
    finally:
        r.stop()


def test_bad_messages_are_logged_counted_and_the_node_keeps_serving(tiny: TinySim) -> None:
    from common.bus import Received
    from common.geometry import Pose
    from common.messages import Odometry, PointCloud

    port = free_port()
    r = router(port)
    conn = BusConfig(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        cfg = MclServiceConfig(map=str(tiny.map_path), pose=[0.0, 0.0, 0.0, 0.0], odom_wait_s=0.0)
        cfg.filter.init = "pose"
        with Bus("mcl", conn, handle_signals=False) as bus:
            node = MclNode(bus, cfg, NdtMap.load(tiny.map_path))
            key = bus.key("lidar/points")
            # bad payloads reach the typed subscriptions exactly as the Zenoh callback hands them on
            node.scans.offer(Received(key, b"\x93garbage", "application/msgpack;PointCloud/1", 0))
            assert node.scans.get(timeout=0) is None  # garbage on the scan queue: counted, skipped
            node.odom_sub.offer(Received(bus.key("odom"), b"", "", 0))
            node.seed_sub.offer(Received(bus.key("gp/seed"), PointCloud(
                stamp_ns=1, points=np.zeros((1, 3), np.float32), intensity=np.zeros(1, np.uint8),
                ring=np.zeros(1, np.uint8)).encode(), "", 0))  # the wrong schema on gp/seed
            assert bus.stats.bad == 3 and node.seeds.newest_not_after(2**62) is None
            # a scan without odometry is counted, not guessed
            scan = PointCloud(stamp_ns=5_000, points=np.random.default_rng(0).uniform(-20, 20, (3000, 3)),
                              intensity=np.zeros(3000, np.uint8), ring=np.zeros(3000, np.uint8))
            node.scans.offer(Received(key, scan.encode(), scan.encoding(), 0))
            got = node.scans.get(timeout=0)
            assert got is not None and node.process(got[0]) is None
            assert node.odom.scans_without_odometry == 1
            # and a good scan with its odometry is served as usual
            node.odom_sub.offer(Received(bus.key("odom"), Odometry(stamp_ns=5_000, T_odom_base=Pose.identity(),
                                                                   covariance=None).encode(), "", 0))
            est = node.process(scan)
            assert est is not None and est.T_map_base is not None and node.updates == 1
            assert "bad 3" in node.summary() and "1 scans without odometry" in node.summary()
    finally:
        r.stop()
