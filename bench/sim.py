"""Benchmark `hyloc sim`: scans per second, ray casting against the rest.

For each preset: world generation, planning of all 16 sessions, scene building, then N scans of
one session through the whole pipeline (ray cast + passes through foliage/fences, noise, loss,
intensity, fixed-point encoding, file write). Time inside open3d's cast_rays is measured by
wrapping the scene's cast, so `rest` = pipeline - cast. Baseline in the same run: casting the
same rays once with open3d alone (no passes, no sensor model): `pipeline / baseline` says what
the sensor model and writing cost on top of bare ray casting.

With `--full P [P ...]` it also writes all 16 sessions of each preset P to a temporary NCLT root
through `simulate_to_disk` (what `hyloc sim --preset P` runs): wall time and size on disk.

    .venv/bin/python bench/sim.py [--presets tiny small] [--scans 200] [--full yard] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.nclt import encode_velodyne_records
from services.sim.config import config_for
from services.sim.core import iter_scans, plan_sessions, session_scene
from services.sim.lidar import T_BASE_SENSOR, ray_pattern
from services.sim.sessions import select_dates
from services.sim.worlds import generate_world
from services.sim.writer import simulate_to_disk


def bench_preset(preset: str, n_scans: int, date: str) -> dict[str, float]:
    cfg = config_for(preset)
    t0 = time.perf_counter()
    world = generate_world(cfg.world, cfg.seed)
    t1 = time.perf_counter()
    plans = plan_sessions(world, cfg)
    t2 = time.perf_counter()
    plan = plans[date]
    scene = session_scene(world, cfg, plan.spec)
    t3 = time.perf_counter()
    n = min(n_scans, plan.n_scans)
    cast_time = [0.0]
    inner = scene.cast

    def timed_cast(o, d):  # type: ignore[no-untyped-def]
        ts = time.perf_counter()
        out = inner(o, d)
        cast_time[0] += time.perf_counter() - ts
        return out

    pattern = ray_pattern(cfg.lidar.azimuth_step_deg)
    tw0 = time.perf_counter()
    for _ in iter_scans(scene, plan, cfg, pattern, stop=1):  # warm-up: loads (or compiles) the kernel
        pass
    warmup_s = time.perf_counter() - tw0
    scene.rays_cast = 0
    scene.cast = timed_cast  # type: ignore[method-assign]
    points = 0
    write_s = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        ts = time.perf_counter()
        for utime, scan in iter_scans(scene, plan, cfg, pattern, stop=n):
            tw = time.perf_counter()
            data = encode_velodyne_records(scan.points_body_ned, scan.intensity, scan.laser_id)
            (Path(tmp) / f"{utime}.bin").write_bytes(data)
            write_s += time.perf_counter() - tw
            points += len(scan.points_body_ned)
        pipeline_s = time.perf_counter() - ts
    rays_total = scene.rays_cast
    # Baseline: the same first-hit rays through open3d only.
    scene.cast = inner  # type: ignore[method-assign]
    T = plan.T_map_base_scans[:n] @ T_BASE_SENSOR
    d = np.einsum("bij,kj->bki", T[:, :3, :3], pattern.dirs_sensor).reshape(-1, 3).astype(np.float32)
    o = np.repeat(T[:, :3, 3], pattern.n_rays, axis=0).astype(np.float32)
    tb = time.perf_counter()
    for k in range(0, len(o), cfg.batch_scans * pattern.n_rays):
        sl = slice(k, k + cfg.batch_scans * pattern.n_rays)
        inner(o[sl], d[sl])
    baseline_s = time.perf_counter() - tb
    return {
        "world_s": t1 - t0,
        "plan_16_sessions_s": t2 - t1,
        "scene_s": t3 - t2,
        "first_scan_s": warmup_s,
        "triangles": float(scene.mesh.n_triangles),
        "scans": float(n),
        "rays_per_scan": float(pattern.n_rays),
        "rays_cast_per_scan": rays_total / n,
        "points_per_scan": points / n,
        "scans_per_s": n / pipeline_s,
        "cast_ms_per_scan": 1e3 * cast_time[0] / n,
        "model_ms_per_scan": 1e3 * (pipeline_s - cast_time[0] - write_s) / n,
        "write_ms_per_scan": 1e3 * write_s / n,
        "cast_share": cast_time[0] / pipeline_s,
        "baseline_cast_only_scans_per_s": n / baseline_s,
        "mrays_per_s": rays_total / cast_time[0] / 1e6,
        "pipeline_over_baseline": pipeline_s / baseline_s,
        "scans_total_16_sessions": float(sum(p.n_scans for p in plans.values())),
    }


def bench_full(preset: str) -> dict[str, float]:
    """All 16 sessions of a preset written to disk (world, plans, ray casting, files, PNG)."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = config_for(preset, out=tmp)
        t0 = time.perf_counter()
        m = simulate_to_disk(cfg, select_dates(None))
        wall = time.perf_counter() - t0
        files = [f for f in Path(tmp).rglob("*") if f.is_file()]
        size = sum(f.stat().st_size for f in files)
        scans = sum(s["scans"] for s in m["sessions"])
        return {"wall_s": wall, "plan_s": m["timing_s"]["plan_s"], "scans": float(scans),
                "scans_per_s": scans / wall, "files": float(len(files)), "bytes": float(size),
                "distance_m": float(sum(s["distance_m"] for s in m["sessions"]))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"])
    ap.add_argument("--scans", type=int, default=200, help="scans per preset (capped by the session)")
    ap.add_argument("--date", default="2012-08-20", help="session to cast (summer: dense foliage)")
    ap.add_argument("--full", nargs="*", default=[], metavar="P", help="presets to write in full (time, size)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    results: dict[str, dict[str, float]] = {}
    print(f"machine: {os.cpu_count()} CPUs; numpy {np.__version__}")
    for preset in args.presets:
        r = bench_preset(preset, args.scans, args.date)
        results[preset] = r
        print(f"[{preset}] world {r['world_s']:.2f} s, plan 16 sessions {r['plan_16_sessions_s']:.2f} s, "
              f"scene {r['scene_s']:.3f} s ({r['triangles']:.0f} triangles), first scan "
              f"{r['first_scan_s']:.2f} s (numba kernel load)")
        print(f"[{preset}] {r['scans']:.0f} scans: {r['scans_per_s']:.1f} scans/s "
              f"({r['points_per_scan']:.0f} points, {r['rays_per_scan']:.0f} rays, "
              f"{r['rays_cast_per_scan']:.0f} cast incl. passes); per scan: cast {r['cast_ms_per_scan']:.2f} ms "
              f"({100 * r['cast_share']:.0f}%, {r['mrays_per_s']:.1f} Mrays/s), sensor model "
              f"{r['model_ms_per_scan']:.2f} ms, encode+write {r['write_ms_per_scan']:.2f} ms")
        print(f"[{preset}] baseline (open3d first hits only): {r['baseline_cast_only_scans_per_s']:.1f} scans/s; "
              f"pipeline / baseline = {r['pipeline_over_baseline']:.2f}x; all 16 sessions "
              f"({r['scans_total_16_sessions']:.0f} scans) ~ {r['scans_total_16_sessions'] / r['scans_per_s']:.0f} s")
    for preset in args.full:
        f = bench_full(preset)
        results[f"{preset}_full"] = f
        print(f"[{preset} full] 16 sessions, {f['scans']:.0f} scans, {f['distance_m']:.0f} m driven: "
              f"{f['wall_s']:.1f} s ({f['scans_per_s']:.1f} scans/s, world + plans {f['plan_s']:.1f} s), "
              f"{f['bytes'] / 1e6:.0f} MB in {f['files']:.0f} files")
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
