"""`hyloc map`: build or inspect the NDT map of the training sessions (System 2's map)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.cli_support import add_common_arguments, maybe_dump, resolve_config, run_main
from common.errors import ConfigError
from common.log import get_logger
from common.ndt_map import NdtMap, NdtMapConfig
from common.progress import progress_bar
from common.rosbag_session import open_session
from common.splits import load_split, world_id
from services.map.config import MapBuildConfig, MapInfoConfig
from services.map.core import NdtMapBuilder
from services.map.view import render_top_view

log = get_logger("map")

DESCRIPTION = """\
Build or inspect the NDT map System 2 localises in.

  hyloc map build --data DIR [--split SPLIT] -o MAP [--resolution R [R ...]]
  hyloc map info MAP

`build` reads every training session of the split (default: the shipped paper split) from the NCLT
root DIR (real or simulated), places each scan at its ground-truth pose (interpolated at the scan
stamp, REP-103 frames) and accumulates per-voxel statistics (count, sum, sum of outer products) at
each resolution: memory grows with the occupied voxels, never with the scans. Voxels with enough
points become NDT cells (mean and covariance, eigenvalues clamped so no cell is singular). Scans
closer than --min-travel to the last used one are skipped (a standing robot would weigh its view
many times). The ground-truth position of every training scan is kept as the explored positions
(the uniform baseline starts there). The map file (.npz, versioned, SHA-256 per array) carries its
build config and world_id (dataset root name + hash of the training dates); a PNG top view is
written beside it (MAP.png).
"""

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc map", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    b = sub.add_parser("build", help="build an NDT map from the training sessions",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("--data", metavar="DIR",
                   help="NCLT root (real or simulated) or a folder of ROS bags (README: your own robot)")
    b.add_argument("--split", metavar="SPLIT", help="split file (default: the shipped paper split)")
    b.add_argument("-o", "--output", metavar="MAP", help="map file to write (.npz)")
    b.add_argument("--resolution", type=float, nargs="+", metavar="R", help="cell size(s) in m, finest first")
    b.add_argument("--scan-stride", type=int, metavar="K", help="use every K-th scan")
    b.add_argument("--min-travel", type=float, metavar="M", help="skip scans until the robot moved M m")
    b.add_argument("--no-png", action="store_false", dest="png", default=None, help="do not write the PNG top view")
    b.add_argument("--no-progress", action="store_false", dest="progress", default=None, help="no progress bar")
    add_common_arguments(b)
    i = sub.add_parser("info", help="print a map file's header (and verify it)")
    i.add_argument("map", metavar="MAP", nargs="?", help="the map file (or map_file in --config FILE)")
    add_common_arguments(i)
    return p

def build_map(data: Path, split_path: str | None, cfg: NdtMapConfig, progress: bool = True) -> NdtMap:
    """The work of `hyloc map build` (importable: tests and the evaluation call it)."""
    split = load_split(split_path)
    builder = NdtMapBuilder(cfg)
    sessions: dict[str, Any] = {}
    for date in split.train:
        session = open_session(data, date)  # an NCLT root or a bag root
        builder.new_session()
        builder.add_explored(session.T_map_base[:, :3, 3])
        used = 0
        bar = progress_bar(total=len(session), desc=f"map {date}", unit="scan", disable=not progress, leave=False,
                   mininterval=0.5)
        for i in range(0, len(session)):
            bar.update(1)
            T = session.T_map_base[i]
            if i % cfg.scan_stride or not builder.wants(T):
                continue
            builder.add_scan(session.scan(i).points_base, T)
            used += 1
            bar.set_postfix(cells=builder.levels[0].m, MB=f"{builder.nbytes / 1e6:.0f}")
        bar.close()
        sessions[date] = {"scans": len(session), "used": used, "skipped": session.skipped}
        log.info("%s: %d of %d scans used, %d voxels so far", date, used, len(session), builder.levels[0].m)
    build_config = {"map": cfg.model_dump(mode="json"), "data": str(Path(data).resolve()),
                    "split": split.to_json(), "sessions": sessions}
    return builder.finish(world_id(data, split), build_config)

def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.action == "info":
        info = resolve_config(MapInfoConfig, args, {"map_file": args.map})
        if maybe_dump(info, args):
            return 0
        if not info.map_file:
            raise ConfigError("hyloc map info: the MAP file is required")
        m = NdtMap.load(info.map_file)
        print(json.dumps({"file": str(m.source), "world_id": m.world_id, "created_utc": m.created_utc,
                          "levels": [{"resolution": lv.resolution, "n_cells": len(lv),
                                      "bounds_m": [b.tolist() for b in lv.bounds()]} for lv in m.levels],
                          "n_explored": len(m.explored_positions), "build_config": m.build_config}, indent=2))
        return 0
    overrides = {"data": args.data, "split": args.split, "output": args.output, "png": args.png,
                 "progress": args.progress,
                 "map": {"resolutions": args.resolution, "scan_stride": args.scan_stride,
                         "min_travel_m": args.min_travel}}
    cfg = resolve_config(MapBuildConfig, args, overrides)
    if maybe_dump(cfg, args):
        return 0
    if not cfg.data or not cfg.output:
        raise ConfigError("hyloc map build: --data DIR and -o MAP are required (or data and output in --config FILE)")
    m = build_map(Path(cfg.data), cfg.split, cfg.map, progress=cfg.progress)
    out = m.save(cfg.output)
    msg = f"hyloc map: wrote {out}: " + ", ".join(f"{len(lv)} cells at {lv.resolution:g} m" for lv in m.levels)
    msg += f", {len(m.explored_positions)} explored positions, world {m.world_id}"
    if cfg.png:
        png = render_top_view(m, out.with_suffix(".png"))
        msg += f"; top view {png}"
    print(msg)
    log.debug("cells per level: %s", [int(np.asarray(len(lv))) for lv in m.levels])
    return 0

def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)

if __name__ == "__main__":
    sys.exit(main())
