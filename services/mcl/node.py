"""MCL node: lidar/points + odom + gp/seed in; mcl/pose, mcl/particles, tf/map_odom out; the
mcl/reset queryable (DESIGN §4, §6).

Each scan is paired with odometry at its exact stamp and, in gp/fixed mode, with the seed whose
source_stamp_ns is the scan's (waiting up to seed_wait_s for it, but not while scans queue behind it, then the
newest seed not older than seed_max_age_s). A pose is published for every scan, `initialising` ones included, so
a lockstep replayer always gets its answer.
"""

from __future__ import annotations

import threading

import msgpack
import numpy as np
import zenoh

from common import topics
from common.bus import Bus, BusConfig, Received
from common.errors import ConfigError, DecodeError
from common.geometry import Pose, euler_to_matrix, invert_transform, make_transform
from common.log import get_logger
from common.messages import Odometry, ParticleSet, PointCloud, PoseEstimate, PoseSeed, Transform
from common.ndt_map import NdtMap
from common.stamp_sync import OdometryBuffer, SeedBuffer
from services.mcl.core import BadInputError, Estimate, NdtMcl
from services.mcl.node_config import MclServiceConfig
from services.mcl.seeding import PosePrior

log = get_logger("mcl")


def seed_from_message(m: PoseSeed) -> PosePrior:
    """The filter's prior of a seed: every component of a multimodal (version 2) seed, else the one."""
    if len(m.components) <= 1:
        return PosePrior(position=np.array(m.position), position_cov=np.array(m.position_cov),
                         quaternion=np.array(m.quaternion), orientation_cov=np.array(m.orientation_cov),
                         source_stamp_ns=m.source_stamp_ns)
    return PosePrior.of_components(m.components, m.source_stamp_ns)


def pose_matrix(xyz_yaw: list[float]) -> np.ndarray:
    x, y, z, yaw = xyz_yaw
    return make_transform(euler_to_matrix(0.0, 0.0, yaw), np.array([x, y, z]))


def estimate_message(est: Estimate, stamp_ns: int) -> PoseEstimate:
    pose = None if est.T_map_base is None else Pose.from_matrix(est.T_map_base)
    return PoseEstimate(stamp_ns=stamp_ns, source_stamp_ns=stamp_ns, T_map_base=pose, covariance=est.covariance,
                        status=est.status, n_particles=est.n_particles, n_eff=float(est.n_eff),
                        update_ms=est.update_ms)


class MclNode:
    def __init__(self, bus: Bus, cfg: MclServiceConfig, ndt_map: NdtMap) -> None:
        self.bus, self.cfg, self.map = bus, cfg, ndt_map
        self.core = NdtMcl(ndt_map, cfg.filter, np.random.default_rng(cfg.rng_seed))
        try:  # MclServiceConfig validates this; a caller may have assigned cfg.filter since
            cfg.check()
        except ValueError as e:
            raise ConfigError(f"mcl: {e}") from e
        if cfg.filter.init == "pose" and cfg.pose is not None:
            self.core.initialise_pose(pose_matrix(cfg.pose))
        self.odom = OdometryBuffer()
        self.seeds: SeedBuffer[PosePrior] = SeedBuffer()
        self.updates = 0
        self.status_counts: dict[str, int] = {}
        self.seeds_of_other_world = 0
        self._resets: list[PosePrior | None] = []
        self._reset_lock = threading.Lock()
        self.scans = bus.subscribe_typed(bus.key(topics.LIDAR_POINTS), PointCloud, capacity=64)
        self.odom_sub = bus.subscribe_typed(bus.key(topics.ODOM), Odometry, self._on_odom)
        self.seed_sub = bus.subscribe_typed(bus.key(topics.GP_SEED), PoseSeed, self._on_seed)
        # BLOCK: a DROP message is lost silently under load, to the recorder too (issue 11, test_load)
        self.pub_pose = bus.publisher(bus.key(topics.MCL_POSE), block=True)
        self.pub_particles = bus.publisher(bus.key(topics.MCL_PARTICLES), block=True)
        self.pub_tf = bus.publisher(bus.key(topics.TF_MAP_ODOM), block=True)
        bus.queryable(bus.key(topics.MCL_RESET), self._on_reset)

    # -------------------------------------------------------------- callbacks (Zenoh threads: quick)
    def _on_odom(self, m: Odometry, rec: Received) -> None:
        if not self.odom.add(m.stamp_ns, m.T_odom_base.matrix()):
            log.debug("odometry out of order at %d", m.stamp_ns)

    def _on_seed(self, m: PoseSeed, rec: Received) -> None:
        if m.world_id != self.map.world_id:
            self.seeds_of_other_world += 1
            if self.seeds_of_other_world == 1:
                log.error("gp/seed of world %r ignored: the map is of world %r", m.world_id, self.map.world_id)
            return
        self.seeds.add(m.source_stamp_ns, seed_from_message(m))

    def _on_reset(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            seed = seed_from_message(PoseSeed.decode(payload)) if payload else None
        except DecodeError as e:
            query.reply_err(f"mcl/reset: payload must be empty or a PoseSeed: {e}".encode())
            return
        with self._reset_lock:
            self._resets.append(seed)
        kind = "seed" if seed is not None else "global"
        log.info("mcl/reset requested (%s)", kind)
        query.reply(self.bus.key(topics.MCL_RESET), msgpack.packb({"accepted": True, "reset": kind}, use_bin_type=True))

    # -------------------------------------------------------------- main loop
    def _apply_resets(self) -> None:
        with self._reset_lock:
            pending, self._resets = self._resets, []
        for seed in pending:
            self.core.reset(seed)
            if seed is None and self.cfg.filter.init == "pose" and self.cfg.pose is not None:
                self.core.initialise_pose(pose_matrix(self.cfg.pose))

    def _seed_for(self, stamp_ns: int) -> PosePrior | None:
        if self.cfg.filter.init not in ("gp", "fixed"):
            return None
        # no waiting while scans queue behind this one: with System 1 slow or gone every scan would wait the whole
        # seed_wait_s and the filter would fall further behind real time (lockstep never queues, so still waits)
        wait_s = self.cfg.seed_wait_s if len(self.scans) == 0 else 0.0
        seed = self.seeds.wait_exact(stamp_ns, wait_s)
        if seed is None:
            seed = self.seeds.newest_not_after(stamp_ns)
            if seed is not None and stamp_ns - seed.source_stamp_ns > self.cfg.seed_max_age_s * 1e9:
                seed = None
        return seed

    def process(self, scan: PointCloud) -> Estimate | None:
        """One scan through the filter; returns the estimate (None when the scan was skipped)."""
        t = scan.stamp_ns
        T_odom = self.odom.for_scan(t, self.cfg.odom_wait_s, log)
        if T_odom is None:
            return None
        try:
            est = self.core.update(scan.points, t, T_odom, self._seed_for(t))
        except BadInputError as e:  # a stale scan or a bad odometry pose: counted bad, logged 1 in 100, skipped
            self.bus.stats.count_bad()
            c = self.core.counters
            if (c.stale_scans + c.rejected_odometry) % 100 == 1:
                log.warning("%s (%d refused so far)", e, c.stale_scans + c.rejected_odometry)
            return None
        self.updates += 1
        self.status_counts[est.status] = self.status_counts.get(est.status, 0) + 1
        if est.lookalike_margin > self.cfg.filter.lookalike.margin:
            log.info("scan %d: a look-alike refused: a place near the lock explains the scan %.2f better; "
                     "not declared localised, the set moved there (%d so far)", t, est.lookalike_margin,
                     self.core.lookalike_moves)
        self.pub_pose.publish(estimate_message(est, t))
        if est.T_map_base is not None:
            T_map_odom = est.T_map_base @ invert_transform(T_odom)
            self.pub_tf.publish(Transform(stamp_ns=t, T_map_odom=Pose.from_matrix(T_map_odom)))
        if self.updates % self.cfg.particles_every == 0 and self.core.n_particles:
            poses, weights = self.core.particles(self.cfg.particles_max)
            self.pub_particles.publish(ParticleSet(stamp_ns=t, source_stamp_ns=t, poses=poses, weights=weights))
        return est

    def run(self) -> None:
        while not self.bus.stop.is_set():
            self._apply_resets()
            got = self.scans.get(timeout=0.1)
            if got is not None:
                self.process(got[0])

    def summary(self) -> str:
        c = self.core.counters
        return (self.bus.stats.summary("mcl") + "; "
                f"{self.updates} updates {self.status_counts}, {self.core.lookalike_moves} look-alikes refused, "
                f"{self.core.lookalike_deferred} declarations withheld as ambiguous, "
                f"{self.odom.scans_without_odometry} scans without odometry, "
                f"{self.seeds_of_other_world} seeds of another world; bad input: {c.stale_scans} stale scans, "
                f"{c.rejected_odometry} refused odometry poses, {c.empty_scans} empty scans, "
                f"{c.nonfinite_points} non-finite points, {c.time_jumps_back} time jumps back")


def run_mcl(cfg: MclServiceConfig, bus_cfg: BusConfig, expected_world_id: str | None = None) -> int:
    ndt_map = NdtMap.load(cfg.map, expected_world_id or cfg.expected_world_id)  # before the bus: refuse early
    with Bus("mcl", bus_cfg) as bus:
        node = MclNode(bus, cfg, ndt_map)
        print(f"mcl: init {cfg.filter.init}, map {cfg.map} ({len(ndt_map.fine)} cells at "
              f"{ndt_map.fine.resolution} m, world {ndt_map.world_id}); in {bus.key(topics.LIDAR_POINTS)}, "
              f"{bus.key(topics.ODOM)}, {bus.key(topics.GP_SEED)}; out {bus.key(topics.MCL_POSE)} "
              f"({bus.endpoints()})", flush=True)
        try:
            node.run()
        finally:
            print(node.summary(), flush=True)
    return 0
