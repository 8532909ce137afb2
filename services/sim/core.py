"""The simulator's pure core: plan every session, then ray-cast its scans. No files, no clock.

`plan_sessions` plans all 16 sessions of the split in a fixed order (training first, so test
sessions know which edges training drove), whatever subset is written: a session's data do not
depend on which others are requested. Each session has its own random streams keyed on
(seed, date, purpose), and each scan its own (seed, date, scan index), so batching, subsets and
progress reporting change no byte.

Times: a session starts on its date at 19:00 UTC plus a random quarter-hour offset. Ground truth
is sampled every 10 ms from the start; odometry every 10 ms 2.5 ms later (its own clock);
scans at ~5 Hz (200 ms ± 1.5 ms jitter) from 0.5 s, never on a ground-truth sample.
"""

from __future__ import annotations

import datetime
from collections.abc import Iterator
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError
from common.geometry import interpolate_transforms, invert_transform
from services.sim.config import SimConfig
from services.sim.lidar import LidarScan, RayPattern, SimScene, ray_pattern, simulate_scans
from services.sim.meshes import Mesh
from services.sim.odometry import Odometry, simulate_odometry
from services.sim.routes import Route, Trajectory, make_trajectory, node_distances, plan_route
from services.sim.sessions import SessionSpec, all_specs
from services.sim.world import World
from services.sim.worlds import generate_world

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

GT_PERIOD_US = 10_000
ODOM_OFFSET_US = 2_500
FIRST_SCAN_S = 0.5
SCAN_JITTER_US = 1_500
SCAN_PHASE_US = 3_173  # keeps scans off the 10 ms ground-truth grid (with the jitter bound)
TAIL_S = 0.4  # ground truth beyond the last scan


class Stream:
    """Purposes of random streams (part of the seed key)."""

    ROUTE = 1
    TRAJECTORY = 2
    ODOMETRY = 3
    CARS = 4
    SCAN = 5
    CLOCK = 6


def stream(seed: int, purpose: int, date_key: int, *more: int) -> np.random.Generator:
    return np.random.default_rng([seed, purpose, date_key, *more])


@dataclass
class SessionPlan:
    """Everything of a session except its scans (which are ray-cast on demand).

    gt_utime (M,) µs and trajectory.T_map_base (M, 4, 4) at 100 Hz; odom_utime (M-1,) with
    odometry (REP-103 odom <- base_link); scan_utime (N,) with T_map_base_scans / T_odom_base_scans
    (N, 4, 4) interpolated at them; new_segment_m: metres driven on held-out edges."""

    spec: SessionSpec
    route: Route
    trajectory: Trajectory
    gt_utime: I64
    odom_utime: I64
    odometry: Odometry
    scan_utime: I64
    T_map_base_scans: F64
    T_odom_base_scans: F64
    edge_distance: F64  # (n_edges,) metres driven on each network edge
    new_segment_m: float

    @property
    def n_scans(self) -> int:
        return len(self.scan_utime)

    @property
    def distance_m(self) -> float:
        return float(self.trajectory.distance[-1])


def session_start_utime(spec: SessionSpec, seed: int) -> int:
    d = datetime.datetime.fromisoformat(spec.date).replace(hour=19, tzinfo=datetime.UTC)
    minutes = int(stream(seed, Stream.CLOCK, spec.date_key).integers(0, 8)) * 15
    return round((d.timestamp() + 60 * minutes) * 1e6)


def _edge_distance(traj: Trajectory, n_edges: int) -> F64:
    step = np.diff(traj.distance)
    e = traj.edge[:-1]
    ok = e >= 0
    # numpy's stubs type bincount as integer; with float weights it returns float64.
    return cast(F64, np.bincount(e[ok], weights=step[ok], minlength=n_edges))


def plan_session(world: World, cfg: SimConfig, spec: SessionSpec, allowed: NDArray[np.bool_],
                 visits: F64) -> SessionPlan:
    """Route, trajectory, clocks and odometry of one session."""
    net = world.network
    rc = cfg.route
    key = spec.date_key
    rng_n = stream(cfg.seed, Stream.ROUTE, key, 0)
    lo, hi = rc.scans_per_session
    n_scans = int(rng_n.integers(lo, hi + 1))
    rate = cfg.lidar.scan_rate_hz
    period_us = round(1e6 / rate)
    need_s = FIRST_SCAN_S + (n_scans - 1) * period_us / 1e6 + TAIL_S + 0.05
    length = need_s * rc.cruise_speed_mps * 1.2 + 20.0
    targets = None
    if spec.new_segments and np.any(net.held_out):
        # One held-out edge per session: one it can reach and drive within its length, preferring
        # those earlier test sessions drove least.
        held = np.flatnonzero(net.held_out)
        dist = node_distances(net, allowed | net.held_out, net.home)
        reach = np.min(dist[net.edges[held]], axis=1) + net.lengths[held]
        score = visits[held] + stream(cfg.seed, Stream.ROUTE, key, 99).gumbel(size=len(held)) * 0.5
        score[reach > 0.8 * length] += 1e6  # out of reach: only if nothing is within reach
        if np.any(np.isfinite(reach)):
            targets = {int(held[np.argmin(score + np.where(np.isfinite(reach), 0.0, np.inf))])}
    traj = None
    for attempt in range(8):  # a longer route until the drive lasts long enough
        route = plan_route(net, allowed, length, stream(cfg.seed, Stream.ROUTE, key, 1 + attempt),
                           visits, targets)
        rng_t = stream(cfg.seed, Stream.TRAJECTORY, key, attempt)
        cruise = float(np.clip(rng_t.normal(rc.cruise_speed_mps, 0.08), 0.6 * rc.cruise_speed_mps,
                               1.3 * rc.cruise_speed_mps))
        traj = make_trajectory(route, world.terrain.height, world.terrain.normal, cruise,
                               rc.lateral_accel_mps2, rc.accel_mps2, rc.stop_probability, rc.stop_duration_s,
                               rc.lateral_offset_m, rc.body_height_m, rng_t, start_pause_s=rc.start_pause_s)
        if traj.duration_s >= need_s:
            break
        length *= 1.6
    assert traj is not None
    if traj.duration_s < need_s:  # only when the walk cannot go on (no drivable edge)
        raise ConfigError(f"session {spec.date}: its route lasts {traj.duration_s:.1f} s, {need_s:.1f} s "
                          "needed for route.scans_per_session; the path network is too small")
    keep = traj.t_s <= need_s
    traj = Trajectory(traj.t_s[keep], traj.T_map_base[keep], traj.speed[keep], traj.edge[keep],
                      traj.distance[keep])
    u0 = session_start_utime(spec, cfg.seed)
    gt_utime = u0 + np.arange(len(traj.t_s), dtype=np.int64) * GT_PERIOD_US
    rng_c = stream(cfg.seed, Stream.CLOCK, key, 1)
    jitter = rng_c.integers(-SCAN_JITTER_US, SCAN_JITTER_US + 1, n_scans)
    scan_utime = (u0 + int(FIRST_SCAN_S * 1e6) + SCAN_PHASE_US
                  + np.arange(n_scans, dtype=np.int64) * period_us + jitter)
    odom_utime = gt_utime[:-1] + ODOM_OFFSET_US
    T_true_odom_t = interpolate_transforms(odom_utime, gt_utime, traj.T_map_base)
    odo = simulate_odometry((odom_utime - u0) / 1e6, T_true_odom_t, cfg.odometry,
                            stream(cfg.seed, Stream.ODOMETRY, key))
    T_map_scans = interpolate_transforms(scan_utime, gt_utime, traj.T_map_base)
    T_odom_scans = interpolate_transforms(scan_utime, odom_utime, odo.T_odom_base)
    ed = _edge_distance(traj, len(net.edges))
    return SessionPlan(spec=spec, route=route, trajectory=traj, gt_utime=gt_utime, odom_utime=odom_utime,
                       odometry=odo, scan_utime=scan_utime, T_map_base_scans=T_map_scans,
                       T_odom_base_scans=T_odom_scans, edge_distance=ed,
                       new_segment_m=float(np.sum(ed[net.held_out])))


def plan_sessions(world: World, cfg: SimConfig, specs: list[SessionSpec] | None = None
                  ) -> dict[str, SessionPlan]:
    """Plan all sessions of the split (training first: their coverage is what tests may drive)."""
    specs = specs if specs is not None else all_specs(cfg.route.new_segments_from)
    net = world.network
    n_e = len(net.edges)
    plans: dict[str, SessionPlan] = {}
    visits = np.zeros(n_e)
    driven = np.zeros(n_e)
    for spec in [s for s in specs if s.role == "train"]:
        p = plan_session(world, cfg, spec, ~net.held_out, visits)
        visits += p.edge_distance / np.maximum(net.lengths, 1.0)
        driven += p.edge_distance
        plans[spec.date] = p
    covered = (driven >= np.minimum(1.0, 0.5 * net.lengths)) & ~net.held_out
    if not np.any(covered):
        covered = ~net.held_out
    visits_test = np.zeros(n_e)
    for spec in [s for s in specs if s.role == "test"]:
        p = plan_session(world, cfg, spec, covered, visits_test)
        visits_test += p.edge_distance / np.maximum(net.lengths, 1.0)
        plans[spec.date] = p
    return {d: plans[d] for d in sorted(plans)}


def session_scene(world: World, cfg: SimConfig, spec: SessionSpec) -> SimScene:
    """The ray-casting scene of one session: static world + its seasonal objects and ground."""
    dyn = world.session_mesh(spec, stream(cfg.seed, Stream.CARS, spec.date_key))
    return SimScene(Mesh.concat([world.static_mesh, dyn]), world.terrain, world.grid,
                    world.ground_reflectivity(spec))


def iter_scans(scene: SimScene, plan: SessionPlan, cfg: SimConfig, pattern: RayPattern | None = None,
               start: int = 0, stop: int | None = None) -> Iterator[tuple[int, LidarScan]]:
    """(utime, scan) for scans start..stop-1 of a session, ray-cast `cfg.batch_scans` at a time."""
    pattern = pattern or ray_pattern(cfg.lidar.azimuth_step_deg)
    stop = plan.n_scans if stop is None else min(stop, plan.n_scans)
    key = plan.spec.date_key
    for b0 in range(start, stop, cfg.batch_scans):
        b1 = min(b0 + cfg.batch_scans, stop)
        rngs = [stream(cfg.seed, Stream.SCAN, key, k) for k in range(b0, b1)]
        scans = simulate_scans(scene, plan.T_map_base_scans[b0:b1], pattern, cfg.lidar, rngs)
        for k, s in zip(range(b0, b1), scans, strict=True):
            yield int(plan.scan_utime[k]), s


def relative_odometry(T_odom_scans: F64) -> F64:
    """odometry_mu.csv's rows: T_prev_cur per scan, the first relative to the odometry origin."""
    prev = np.concatenate([np.eye(4)[None], T_odom_scans[:-1]])
    return invert_transform(prev) @ T_odom_scans


def build(cfg: SimConfig) -> tuple[World, dict[str, SessionPlan]]:
    """World and all session plans for a config."""
    world = generate_world(cfg.world, cfg.seed)
    return world, plan_sessions(world, cfg)
