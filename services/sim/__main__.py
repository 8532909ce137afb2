"""`hyloc sim`: write simulated NCLT-format sessions of a synthetic campus or container yard."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError

from common.cli_support import add_common_arguments, run_main
from common.config import merge_overrides, read_config_file, validation_fields
from common.errors import ConfigError
from common.log import get_logger, setup_logging
from common.progress import progress_bar
from services.sim.config import PRESETS, SimConfig, SimRunConfig, deep_merge, preset_data
from services.sim.sessions import select_dates, split_roles

log = get_logger("sim")
#: The config file's (and --dump-config's) section holding the SimRunConfig.
RUN_SECTION = "run"

DESCRIPTION = """\
Simulate a campus and write sessions in the exact NCLT on-disk format.

A 3D world (terrain, buildings of varied footprint and height, trees, poles, walls, fences,
hedges, parked cars, construction sites) is ray-cast as the Velodyne HDL-32E of the NCLT Segway
(32 lasers at NCLT's elevations, mounting and laser ids; range noise, dropouts, intensity by
surface; far returns beyond 63.8 m kept). The robot drives a path network; ground truth at
100 Hz, wheel odometry with drift, scans at ~5 Hz. Sessions carry the 16 dates of the shipped
split (8 training, 8 test) and differ as a campus does over a year: foliage, snow, parked cars,
construction, and later test sessions driving path segments no training session drove.

Presets: tiny (tests: seconds), small (the demo: ~250 x 250 m), campus (~0.5 km², benchmarks),
yard (~250 x 250 m of open paving, hard for global localisation: blocks of identical shipping
containers on a regular grid, some moved, removed or added every session, identical high-mast
lights at every aisle crossing, buildings only beyond the perimeter fence; routes along and
across the rows in both directions), yard_tiny (the yard for tests: seconds).
The same --seed gives the same bytes. Writes <out>/<date>/..., <out>/ground_truth/...,
<out>/sim_world.json (what was simulated) and <out>/sim_map.png (the world and every route).
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc sim", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), help="world and session size (default: small)")
    p.add_argument("--out", metavar="DIR", help="NCLT root to write (created if missing)")
    p.add_argument("--seed", type=int, help="world and session seed (default 0)")
    p.add_argument("--sessions", nargs="+", metavar="D",
                   help="dates to write (default: all 16 of the split: " + " ".join(sorted(split_roles())) + ")")
    p.add_argument("--no-progress", action="store_false", dest="progress", default=None, help="no progress bar")
    add_common_arguments(p)
    return p


def resolve(args: argparse.Namespace) -> tuple[SimConfig, SimRunConfig]:
    """Preset defaults <- --config FILE <- flags, for what is simulated and for how the run reports."""
    file_data: dict[str, Any] = read_config_file(args.config) if args.config else {}
    run = resolve_run(args, file_data.pop(RUN_SECTION, {}))
    preset = args.preset or file_data.get("preset") or "small"
    try:
        base = preset_data(str(preset))
    except ConfigError as e:  # only the file's preset can be unknown: argparse checked --preset
        raise ConfigError(f"{args.config}: {e}") from e
    data = deep_merge(base, file_data)
    data = deep_merge(data, {"preset": args.preset, "seed": args.seed, "out": args.out, "sessions": args.sessions})
    try:  # validated here, not by build_config: the data is already merged, and the error must name the file
        return SimConfig.model_validate(data), run
    except ValidationError as e:
        raise ConfigError(f"{args.config or 'command line'}: invalid {SimConfig.__name__}: {_fields(e)}") from e


def resolve_run(args: argparse.Namespace, section: Any) -> SimRunConfig:
    """The file's `run` section <- --no-progress, --log-level."""
    if not isinstance(section, dict):
        raise ConfigError(f"{args.config}: {RUN_SECTION}: expected an object, found {type(section).__name__}")
    data = merge_overrides(section, {"progress": args.progress, "log_level": args.log_level})
    try:
        return SimRunConfig.model_validate(data)
    except ValidationError as e:  # only the file can be wrong: argparse checked the flags
        raise ConfigError(f"{args.config}: invalid {SimRunConfig.__name__}: {_fields(e, RUN_SECTION + '.')}") from e


def _fields(e: ValidationError, prefix: str = "") -> str:
    """Each invalid key of `e` with pydantic's reason and the value found, on one line (as build_config)."""
    return validation_fields(e, prefix)


def config_json(cfg: SimConfig, run: SimRunConfig) -> str:
    """--dump-config: the SimConfig with the SimRunConfig as its `run` section (a file --config reads back)."""
    return json.dumps({**cfg.model_dump(mode="json"), RUN_SECTION: run.model_dump(mode="json")}, indent=2,
                      sort_keys=True)


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg, run = resolve(args)
    if args.dump_config:
        print(config_json(cfg, run))
        return 0
    if run.log_level is not None:  # run_main applied a --log-level flag already; this also covers the file's
        setup_logging(run.log_level)
    from services.sim.writer import simulate_to_disk  # heavy imports (open3d) only when running

    dates = select_dates(cfg.sessions)
    t0 = time.perf_counter()
    bar = progress_bar(total=0, unit="scan", disable=not run.progress, dynamic_ncols=True, desc="sim",
                       mininterval=1.0)

    def on_total(n: int) -> None:
        bar.total = n
        bar.refresh()

    current = [""]

    def progress(n: int, date: str) -> None:
        if current[0] != date:
            current[0] = date
            bar.set_description(date, refresh=False)
        bar.update(n)

    try:
        manifest = simulate_to_disk(cfg, dates, progress=progress, on_total=on_total)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    n_scans = sum(s["scans"] for s in manifest["sessions"] if s["date"] in dates)
    print(f"hyloc sim: wrote {len(dates)} sessions, {n_scans} scans to {cfg.out} in {elapsed:.1f} s "
          f"({n_scans / max(elapsed, 1e-9):.0f} scans/s); map: {cfg.out}/sim_map.png")
    for s in manifest["sessions"]:
        if s["date"] in dates:
            new = f"  new segments {s['new_segment_m']:.0f} m" if s["new_segment_m"] > 0 else ""
            print(f"  {s['date']} {s['role']:5s} {s['scans']:5d} scans {s['distance_m']:7.1f} m "
                  f"foliage {s['foliage']:.2f}{' snow' if s['snow'] else ''}{new}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
