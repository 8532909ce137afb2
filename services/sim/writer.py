"""Write simulated sessions as an NCLT root (the canonical layout of `common.nclt.session_paths`).

Per session: `velodyne_sync/<utime>.bin`, `odometry_mu_100hz.csv` + `odometry_cov_100hz.csv`,
`odometry_mu.csv` + `odometry_cov.csv` (relative, one row per scan), and
`ground_truth/groundtruth_<date>.csv` + `ground_truth_cov/cov_<date>.csv` (at ~8 m SLAM-node
spacing). Poses are converted from hyloc's REP-103 to NCLT's NED (T' = F T F) here, the only
place. Also `<root>/sim_world.json` (what was simulated, for later tools) and `<root>/sim_map.png`.
"""

from __future__ import annotations

import datetime
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import nclt
from common.errors import ConfigError, DatasetError
from common.geometry import matrix_to_xyzrph, ned_to_rep103_transform
from common.log import get_logger
from services.sim.config import SimConfig
from services.sim.core import SessionPlan, iter_scans, plan_sessions, relative_odometry, session_scene
from services.sim.lidar import ray_pattern
from services.sim.world import World
from services.sim.worlds import generate_world

log = get_logger("sim")
F64 = NDArray[np.float64]
WORLD_FILE = "sim_world.json"
MAP_FILE = "sim_map.png"
FORMAT_VERSION = 1
GT_NODE_SPACING_M = 8.0
#: J = diag(1, -1, -1, 1, -1, -1) maps REP-103 (x, y, z, roll, pitch, yaw) covariances to NED and back.
_J = np.array([1.0, -1.0, -1.0, 1.0, -1.0, -1.0])


def to_ned_xyzrph(T_rep103: F64) -> F64:
    """(M, 4, 4) REP-103 poses -> (M, 6) NCLT x, y, z, roll, pitch, heading between NED frames."""
    return matrix_to_xyzrph(ned_to_rep103_transform(T_rep103))


def cov_to_ned(cov: F64) -> F64:
    return cov * np.multiply.outer(_J, _J)


def ground_truth_cov(plan: SessionPlan, rng: np.random.Generator) -> tuple[NDArray[np.int64], F64]:
    """Covariance at SLAM nodes every ~8 m driven (and the first sample): small, slightly varying."""
    d = plan.trajectory.distance
    node = np.r_[0, np.flatnonzero(np.diff(np.floor(d / GT_NODE_SPACING_M)) > 0) + 1]
    m = len(node)
    sd = np.array([0.03, 0.03, 0.05, np.deg2rad(0.15), np.deg2rad(0.15), np.deg2rad(0.3)])
    scale = rng.uniform(0.7, 1.5, (m, 1))
    cov = np.zeros((m, 6, 6))
    idx = np.arange(6)
    cov[:, idx, idx] = (sd[None] * scale) ** 2
    return plan.gt_utime[node], cov


def write_session_files(root: Path, plan: SessionPlan, seed: int) -> None:
    """Everything of a session but its scans."""
    p = nclt.session_paths(root, plan.spec.date)
    assert p.ground_truth and p.ground_truth_cov and p.odometry_mu_100hz and p.odometry_cov_100hz
    assert p.odometry_mu and p.odometry_cov
    nclt.write_groundtruth_csv(p.ground_truth, plan.gt_utime, to_ned_xyzrph(plan.trajectory.T_map_base))
    gu, gc = ground_truth_cov(plan, np.random.default_rng([seed, 77, plan.spec.date_key]))
    nclt.write_cov_csv(p.ground_truth_cov, gu, gc)
    nclt.write_odometry_mu_100hz(p.odometry_mu_100hz, plan.odom_utime, to_ned_xyzrph(plan.odometry.T_odom_base))
    nclt.write_odometry_cov_100hz(p.odometry_cov_100hz, plan.odom_utime, cov_to_ned(plan.odometry.cov))
    nclt.write_odometry_mu_relative(p.odometry_mu, plan.scan_utime, to_ned_xyzrph(relative_odometry(
        plan.T_odom_base_scans)))
    # Relative covariance: growth of the absolute one since the previous scan (diagonal).
    cov_s = np.stack([np.interp(plan.scan_utime, plan.odom_utime, plan.odometry.cov[:, i, i]) for i in range(6)], 1)
    inc = np.maximum(np.diff(np.r_[np.zeros((1, 6)), cov_s], axis=0), 1e-10)
    rel = np.zeros((len(inc), 6, 6))
    rel[:, np.arange(6), np.arange(6)] = inc
    nclt.write_cov_csv(p.odometry_cov, plan.scan_utime, cov_to_ned(rel))


def world_summary(world: World) -> dict[str, Any]:
    t = world.trees
    x0, x1, y0, y1 = world.extent
    out: dict[str, Any] = {
        "extent_map_m": {"x_min": x0, "x_max": x1, "y_min": y0, "y_max": y1},
        "extent_ned_m": {"north_min": x0, "north_max": x1, "east_min": -y1, "east_max": -y0},
        "buildings": len(world.buildings),
        "trees": len(t.xy),
        "conifers": int(np.count_nonzero(t.conifer)),
        "poles": len(world.poles_xy),
        "wall_segments": len(world.walls),
        "parking_slots": len(world.parking_xy),
        "path_edges": len(world.network.edges),
        "held_out_edges": int(np.count_nonzero(world.network.held_out)),
        "path_length_m": float(np.sum(world.network.lengths)),
        "static_triangles": world.static_mesh.n_triangles,
        "construction_sites": [
            {"start": _iso(s.start), "end": _iso(s.end),
             "centre_ned_m": [float(s.centre[0]), float(-s.centre[1])], "size_m": [float(v) for v in s.size]}
            for s in world.sites],
    }
    st = world.containers
    if st is not None:  # a yard (a campus's summary keeps its bytes)
        out["containers"] = {"slots": len(st.xy), "blocks": int(st.block.max()) + 1 if len(st.block) else 0,
                             "base_layout": int(st.base.sum()), "max_tiers": st.max_tiers,
                             "lengths_m": sorted({float(v) for v in st.length}),
                             "moved_share_per_session": st.moved_share}
    return out


def _iso(ordinal: int) -> str:
    return datetime.date.fromordinal(ordinal).isoformat()


def session_summary(plan: SessionPlan) -> dict[str, Any]:
    s = plan.spec
    return {"date": s.date, "role": s.role, "scans": plan.n_scans, "duration_s": round(plan.trajectory.duration_s, 3),
            "distance_m": round(plan.distance_m, 2), "new_segment_m": round(plan.new_segment_m, 2),
            "foliage": round(s.foliage, 3), "snow": s.snow, "car_occupancy": round(s.car_occupancy, 3)}


def _identity(cfg: SimConfig) -> dict[str, Any]:
    """What makes two runs the same world (sessions and out excluded)."""
    d = cfg.model_dump(mode="json")
    d.pop("sessions", None)
    d.pop("out", None)
    d.pop("batch_scans", None)
    return d


def _existing_sessions(root: Path, cfg: SimConfig) -> list[dict[str, Any]]:
    """Sessions already recorded in root's sim_world.json; ConfigError if it is another world."""
    f = root / WORLD_FILE
    if not f.exists():
        # Never overwrite (and delete scans of) NCLT data this simulator did not write.
        found = [d.name for d in root.iterdir() if d.is_dir() and d.name not in ("ground_truth", "ground_truth_cov")]
        if found or (root / "ground_truth").exists():
            raise ConfigError(f"{root}: holds files not written by hyloc sim (no {WORLD_FILE}; found "
                              f"{', '.join(sorted(found)[:3]) or 'ground_truth/'}); choose an empty or new --out")
        return []
    try:
        old = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{f}: unreadable simulator manifest ({e}); remove it or choose another --out") from e
    if old.get("config_identity") != _identity(cfg):
        raise ConfigError(f"{f}: {root} holds another simulated world (other preset, seed or config); "
                          "choose another --out or remove it")
    return list(old.get("sessions", []))


def simulate_to_disk(cfg: SimConfig, dates: list[str],
                     progress: Callable[[int, str], None] | None = None,
                     on_total: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Generate the world, plan all sessions, write `dates` under cfg.out. Returns the manifest."""
    if cfg.out is None:
        raise ConfigError("out: the NCLT root to write is required (--out DIR)")
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    previous = _existing_sessions(root, cfg)
    t0 = time.perf_counter()
    world = generate_world(cfg.world, cfg.seed)
    plans = plan_sessions(world, cfg)
    t_plan = time.perf_counter() - t0
    log.info("world and %d session plans in %.1f s: %d buildings, %d trees, %d triangles", len(plans), t_plan,
             len(world.buildings), len(world.trees.xy), world.static_mesh.n_triangles)
    if on_total is not None:
        on_total(sum(plans[d].n_scans for d in dates))
    pattern = ray_pattern(cfg.lidar.azimuth_step_deg)
    timing: dict[str, float] = {"plan_s": t_plan}
    for date in dates:
        plan = plans[date]
        ts = time.perf_counter()
        paths = nclt.session_paths(root, date)
        assert paths.velodyne_sync is not None
        if paths.velodyne_sync.exists():  # stale scans of an earlier run would mix in
            shutil.rmtree(paths.velodyne_sync)
        paths.velodyne_sync.mkdir(parents=True)
        write_session_files(root, plan, cfg.seed)
        scene = session_scene(world, cfg, plan.spec)
        sync = paths.velodyne_sync
        for utime, scan in iter_scans(scene, plan, cfg, pattern):
            data = nclt.encode_velodyne_records(scan.points_body_ned, scan.intensity, scan.laser_id)
            (sync / f"{utime}.bin").write_bytes(data)
            if progress is not None:
                progress(1, date)
        timing[date] = time.perf_counter() - ts
        log.debug("session %s: %d scans in %.1f s", date, plan.n_scans, timing[date])
    by_date = {s["date"]: s for s in previous}
    by_date.update({d: session_summary(plans[d]) for d in dates})
    sessions = [by_date[d] for d in sorted(by_date)]
    manifest = {
        "format": "hyloc-sim",
        "version": FORMAT_VERSION,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "frames": "ground truth in an NED world frame (x North, y East, z down) centred on the campus; "
                  "internally REP-103 map = F * NED (x North, y West, z up)",
        "world": world_summary(world),
        "sessions": sessions,
        "split": {"train": [s["date"] for s in sessions if s["role"] == "train"],
                  "test": [s["date"] for s in sessions if s["role"] == "test"]},
        "config_identity": _identity(cfg),
        "config": cfg.model_dump(mode="json"),
    }
    (root / WORLD_FILE).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    from services.sim.plot import plot_world  # matplotlib only when writing

    shown = {d: plans[d] for d in sorted(by_date) if d in plans}
    plot_world(world, shown, root / MAP_FILE,
               title=f"hyloc sim: preset {cfg.preset}, seed {cfg.seed}, "
                     f"{world.extent[1] - world.extent[0]:.0f} x {world.extent[3] - world.extent[2]:.0f} m")
    manifest["timing_s"] = timing
    return manifest
