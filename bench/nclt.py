"""Benchmark NCLT decoding: velodyne_sync scans/s and ground-truth CSV rows/s.

Writes random scans (default 200 files of 60k points, like one HDL-32E revolution) to a temporary folder,
then times, on the same warm files:
  floor     `numpy.fromfile` of the bytes (no decoding: the I/O + allocation floor),
  naive     structured-dtype decode, one field at a time in float64, then stacked and flipped,
  hyloc     `common.nclt.read_velodyne_sync` (what NcltSession.scan uses),
  session   `NcltSession.scan(i)` over a session (adds the pose lookup and the Scan record).
Ratios are against the floor measured in the same run (1.0 = as fast as just reading the bytes).
Also times `read_xyzrph_csv` on a written ground-truth file (default 200k rows, ~33 min at 100 Hz).

Usage: python bench/nclt.py [--scans 200] [--points 60000] [--repeat 3] [--csv-rows 200000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.nclt import (
    VELODYNE_RECORD_DTYPE,
    NcltSession,
    read_velodyne_sync,
    read_xyzrph_csv,
    session_paths,
    write_groundtruth_csv,
    write_odometry_mu_100hz,
)


def naive_decode(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rec = np.fromfile(path, dtype=VELODYNE_RECORD_DTYPE)
    x = rec["x"] * 0.005 - 100.0
    y = rec["y"] * 0.005 - 100.0
    z = rec["z"] * 0.005 - 100.0
    return np.stack([x, -y, -z], axis=1).astype(np.float32), rec["i"].copy(), rec["l"].copy()


def best_rate(fn: Callable[[], int], repeat: int) -> float:
    """Best items/s over `repeat` runs of fn (which returns the number of items it processed)."""
    best = 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        n = fn()
        dt = time.perf_counter() - t0
        best = max(best, n / dt)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=200, help="number of velodyne_sync files to write")
    ap.add_argument("--points", type=int, default=60000, help="points per scan")
    ap.add_argument("--repeat", type=int, default=3, help="timed passes; the best is reported")
    ap.add_argument("--csv-rows", type=int, default=200_000, help="ground-truth rows for the CSV timing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures last")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)

    with tempfile.TemporaryDirectory(prefix="hyloc_bench_nclt_") as tmp:
        root = Path(tmp)
        date = "2012-01-08"
        sp = session_paths(root, date)
        assert sp.velodyne_sync is not None and sp.ground_truth is not None
        assert sp.odometry_mu_100hz is not None
        sp.velodyne_sync.mkdir(parents=True)
        ut0 = 1_326_030_975_000_000
        utimes = ut0 + 200_000 * np.arange(args.scans, dtype=np.int64)
        rec = np.empty(args.points, dtype=VELODYNE_RECORD_DTYPE)
        paths = []
        for u in utimes:
            for k in ("x", "y", "z"):
                rec[k] = rng.integers(0, 65536, args.points)
            rec["i"] = rng.integers(0, 256, args.points)
            rec["l"] = rng.integers(0, 32, args.points)
            p = sp.velodyne_sync / f"{u}.bin"
            rec.tofile(p)
            paths.append(p)
        t = ut0 + 10_000 * np.arange(int((utimes[-1] - ut0) / 10_000) + 2, dtype=np.int64)
        xyzrph = np.column_stack([np.linspace(0, 100, len(t)), np.zeros((len(t), 4)),
                                  np.linspace(0, 3, len(t))])
        write_groundtruth_csv(sp.ground_truth, t, xyzrph)
        write_odometry_mu_100hz(sp.odometry_mu_100hz, t, xyzrph)
        session = NcltSession.open(root, date)
        assert len(session) == args.scans

        # Sanity: the fast decoder agrees with the naive one on these files.
        a, b = read_velodyne_sync(paths[0])[0], naive_decode(paths[0])[0]
        max_diff = float(np.abs(a - b).max())

        def floor() -> int:
            for p in paths:
                np.fromfile(p, dtype=np.uint8)
            return len(paths)

        def naive() -> int:
            for p in paths:
                naive_decode(p)
            return len(paths)

        def hyloc() -> int:
            for p in paths:
                read_velodyne_sync(p)
            return len(paths)

        def via_session() -> int:
            for i in range(len(session)):
                session.scan(i)
            return len(session)

        floor()  # warm the page cache
        rates = {name: best_rate(fn, args.repeat) for name, fn in
                 (("floor", floor), ("naive", naive), ("hyloc", hyloc), ("session", via_session))}

        csv_path = root / "gt_bench.csv"
        tc = ut0 + 10_000 * np.arange(args.csv_rows, dtype=np.int64)
        write_groundtruth_csv(csv_path, tc, rng.normal(size=(args.csv_rows, 6)))
        csv_rate = best_rate(lambda: len(read_xyzrph_csv(csv_path)[0]), args.repeat)

    mpts = args.points / 1e6
    figures = {
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, {platform.python_implementation()} "
                   f"{platform.python_version()}, numpy {np.__version__}",
        "scans": args.scans,
        "points_per_scan": args.points,
        "floor_scans_per_s": round(rates["floor"], 1),
        "naive_scans_per_s": round(rates["naive"], 1),
        "hyloc_scans_per_s": round(rates["hyloc"], 1),
        "session_scans_per_s": round(rates["session"], 1),
        "hyloc_mpoints_per_s": round(rates["hyloc"] * mpts, 1),
        "hyloc_vs_floor": round(rates["hyloc"] / rates["floor"], 3),
        "naive_vs_floor": round(rates["naive"] / rates["floor"], 3),
        "hyloc_vs_naive": round(rates["hyloc"] / rates["naive"], 2),
        "session_vs_floor": round(rates["session"] / rates["floor"], 3),
        "fast_vs_naive_max_abs_diff_m": max_diff,
        "csv_rows": args.csv_rows,
        "csv_rows_per_s": round(csv_rate),
    }
    print(f"velodyne_sync decode, {args.scans} files x {args.points} points (best of {args.repeat}):")
    for name in ("floor", "naive", "hyloc", "session"):
        print(f"  {name:8s} {rates[name]:8.1f} scans/s  {rates[name] * mpts:7.1f} Mpoints/s  "
              f"x{rates[name] / rates['floor']:.3f} of floor")
    print(f"  hyloc / naive = {figures['hyloc_vs_naive']}, max |fast - naive| = {max_diff:.2e} m")
    print(f"ground-truth CSV read: {csv_rate:,.0f} rows/s ({args.csv_rows} rows)")
    if args.json:
        print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
