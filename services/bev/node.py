"""BEV node: lidar/points + odom in, bev out (DESIGN §4, §7 bev).

Each scan is paired with the odometry at its exact stamp (the replayer sends one; live, it is
interpolated between the bracketing 100 Hz samples), waiting up to odom_wait_s for it; a scan without
odometry is counted and skipped, never guessed. One BevImage per scan, published with congestion control
BLOCK. Window resets (odometry gap or jump) are logged and carried in the message.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from common import topics
from common.bus import Bus, BusConfig, Received
from common.log import get_logger
from common.messages import BevImage, Odometry, PointCloud
from common.stamp_sync import OdometryBuffer
from services.bev.config import BevServiceConfig
from services.bev.core import BevAccumulator, BevResult, StaleScanError

log = get_logger("bev")
TIMING_WINDOW = 10_000  # update times kept for the summary median (issue 11: bounded)


def bev_message(res: BevResult, node_cfg: BevServiceConfig) -> BevImage:
    c = node_cfg.bev
    return BevImage(stamp_ns=res.source_stamp_ns, image=res.image, resolution_m=c.resolution_m, size_m=c.size_m,
                    z_min_m=c.z_min_m, z_max_m=c.z_max_m, n_scans=res.n_scans, source_stamp_ns=res.source_stamp_ns,
                    window_reset=res.window_reset, reset_reason=res.reset_reason)


class BevNode:
    def __init__(self, bus: Bus, cfg: BevServiceConfig) -> None:
        self.bus, self.cfg = bus, cfg
        self.acc = BevAccumulator(cfg.bev)
        self.odom = OdometryBuffer()
        self.images = 0
        # the newest TIMING_WINDOW update times only (for the exit median): a list grew by one per scan forever
        self.update_ms: deque[float] = deque(maxlen=TIMING_WINDOW)
        # scans queue (never block Zenoh's thread); odometry goes straight into the buffer
        # scans queue, decoded off Zenoh's thread; odometry goes straight into the buffer (bad ones counted)
        self.scans = bus.subscribe_typed(bus.key(topics.LIDAR_POINTS), PointCloud, capacity=64)
        self.odom_sub = bus.subscribe_typed(bus.key(topics.ODOM), Odometry, self._on_odom)
        self.pub = bus.publisher(bus.key(topics.BEV), block=True)

    def _on_odom(self, m: Odometry, rec: Received) -> None:
        if not self.odom.add(m.stamp_ns, m.T_odom_base.matrix()):
            log.debug("odometry out of order at %d", m.stamp_ns)

    def process(self, scan: PointCloud) -> BevResult | None:
        """One scan into the window and one BevImage out; None when the scan was dropped."""
        t = scan.stamp_ns
        T_odom = self.odom.for_scan(t, self.cfg.odom_wait_s, log)
        if T_odom is None:
            return None
        t0 = time.perf_counter()
        try:
            res = self.acc.update(t, scan.points, T_odom)
        except StaleScanError as e:  # a duplicate or out-of-order scan: counted bad, logged 1 in 100, skipped
            self.bus.stats.count_bad()
            if self.acc.counters.stale_scans % 100 == 1:
                log.warning("%s (%d stale so far)", e, self.acc.counters.stale_scans)
            return None
        self.update_ms.append(1e3 * (time.perf_counter() - t0))
        if res.window_reset:
            log.warning("scan %d: BEV window reset: %s", t, res.reset_reason)
        self.pub.publish(bev_message(res, self.cfg))
        self.images += 1
        return res

    def run(self) -> None:
        while not self.bus.stop.is_set():
            got = self.scans.get(timeout=0.1)
            if got is not None:
                self.process(got[0])

    def summary(self) -> str:
        ms = f", update median {np.median(self.update_ms):.2f} ms" if self.update_ms else ""
        return (self.bus.stats.summary("bev") + "; "
                f"{self.images} images, {self.acc.resets} window resets, "
                f"{self.odom.scans_without_odometry} scans without odometry{ms}; bad input: "
                f"{self.acc.counters.stale_scans} stale scans, {self.acc.counters.empty_scans} empty scans, "
                f"{self.acc.counters.nonfinite_points} non-finite points")


def run_bev(cfg: BevServiceConfig, bus_cfg: BusConfig) -> int:
    with Bus("bev", bus_cfg) as bus:
        node = BevNode(bus, cfg)
        node.acc.warm_up()
        c = cfg.bev
        print(f"bev: {c.pixels}x{c.pixels} px at {c.resolution_m:g} m ({c.preset} preset geometry {c.size_m:g} m), "
              f"k {c.k}, z {c.z_min_m:g}..{c.z_max_m:g} m; in {bus.key(topics.LIDAR_POINTS)}, "
              f"{bus.key(topics.ODOM)}; out {bus.key(topics.BEV)} ({bus.endpoints()})", flush=True)
        try:
            node.run()
        finally:
            print(node.summary(), flush=True)
    return 0
