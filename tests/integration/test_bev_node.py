"""`hyloc bev` as a real process on a loopback bus: one BevImage per scan, equal to the in-process
BevAccumulator fed the same scans and odometry; window growth to k, a reset on an odometry gap, a garbage
payload and a scan without odometry counted while the node goes on."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from common import topics
from common.bus import Bus, BusConfig, wait_for_subscribers
from common.geometry import Pose
from common.messages import BevImage, Odometry, PointCloud
from services.bev.config import BevConfig
from services.bev.core import BevAccumulator
from tests.support.bev_scene import drive_poses, scan_from, scene_points_odom
from tests.support.procs import free_port, hyloc, router

pytestmark = pytest.mark.integration
K = 4
T0 = 1_326_030_975_000_000_000
STEP = 100_000_000


def test_bev_node_publishes_the_in_process_images() -> None:
    world = scene_points_odom()
    poses = [Pose.from_matrix(T) for T in drive_poses(9)]  # through the wire form, as the node sees them
    # (stamp, pose index, odometry sent?) — a 1.5 s gap before scan 6 resets the window; the last scan has
    # no odometry (none at or after its stamp ever comes), so it is skipped after the node's wait
    plan = [(T0 + i * STEP, i, True) for i in range(6)]
    plan += [(T0 + 20 * STEP, 6, True), (T0 + 21 * STEP, 7, True), (T0 + 22 * STEP, 8, False)]
    port = free_port()
    r = router(port)
    bev = None
    try:
        bev = hyloc("bev", "--k", str(K), "--odom-wait", "0.3", "--max-gap", "1.0", port=port)
        bev.wait_for("bev: 200x200", timeout=60)
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        with Bus("tester", conn, token=False, handle_signals=False) as bus:
            out = bus.subscribe(bus.key(topics.BEV), capacity=1024)
            pub_scan = bus.publisher(bus.key(topics.LIDAR_POINTS), block=True)
            pub_odom = bus.publisher(bus.key(topics.ODOM), block=True)
            assert wait_for_subscribers(bus, pub_scan.key, 20) and wait_for_subscribers(bus, pub_odom.key, 20)
            time.sleep(0.3)
            for n, (t, i, with_odom) in enumerate(plan):
                pts = scan_from(poses[i].matrix(), world)
                if with_odom:
                    pub_odom.publish(Odometry(stamp_ns=t, T_odom_base=poses[i], covariance=None))
                pub_scan.publish(PointCloud(stamp_ns=t, points=pts, intensity=np.zeros(len(pts), np.uint8),
                                            ring=np.zeros(len(pts), np.uint8)))
                if n == 2:
                    pub_scan.put_raw(b"\x93garbage", "application/msgpack;PointCloud/1")
                    pub_odom.put_raw(b"", "application/msgpack;Odometry/1")
            msgs: list[BevImage] = []
            deadline = time.monotonic() + 30
            while len(msgs) < 8 and time.monotonic() < deadline:
                rec = out.get(timeout=0.2)
                if rec is not None:
                    msgs.append(BevImage.decode(rec.payload))
            time.sleep(0.3)
            msgs += [BevImage.decode(rec.payload) for rec in out.drain()]
        assert bev.stop(signal.SIGINT) == 0, bev.output()[-3000:]
    finally:
        if bev is not None:
            bev.kill()
        r.stop()

    served = [p for p in plan if p[2]]
    assert [m.source_stamp_ns for m in msgs] == [t for t, _, _ in served], bev.output()[-3000:]
    assert [m.n_scans for m in msgs] == [1, 2, 3, 4, 4, 4, 1, 2]
    assert [m.window_reset for m in msgs] == [False] * 6 + [True, False]
    assert "gap of 1.500 s" in msgs[6].reset_reason
    acc = BevAccumulator(BevConfig(k=K))
    for m, (t, i, _) in zip(msgs, served, strict=True):
        want = acc.update(t, scan_from(poses[i].matrix(), world), poses[i].matrix())
        assert (m.stamp_ns, m.resolution_m, m.size_m, m.z_min_m, m.z_max_m) == (t, 0.5, 100.0, -2.0, 8.0)
        np.testing.assert_array_equal(m.image, want.image)
    assert np.count_nonzero(msgs[5].image) > np.count_nonzero(msgs[0].image)  # the window filled in
    log = bev.output()
    assert "BEV window reset: odometry gap" in log
    assert "bad 2" in log and "8 images, 1 window resets, 1 scans without odometry" in log, log[-3000:]
