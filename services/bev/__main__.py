"""`hyloc bev [--preset small|paper] [--k N]`: the BEV accumulator on the bus."""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Sequence

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from common.config import build_config
from services.bev.config import PRESETS, BevConfig, BevServiceConfig

DESCRIPTION = (
    "Bird's-eye-view accumulator (the input of System 1). Subscribes lidar/points and odom; for every scan "
    "publishes one BevImage on bev: the last k scans superimposed in the current base_link by odometry, as a "
    "height image centred on the robot (forward is up, left is left; each pixel the highest point in its "
    "column within the z window, scaled to 1-255, 0 where empty).",
    "Each scan is paired with the odometry at its exact stamp (waiting --odom-wait s); a scan without "
    "odometry is counted and skipped. An odometry gap (> --max-gap s) or jump (> --max-jump m) resets the "
    "window to the new scan: it is logged, and the message says so (window_reset, reset_reason).",
    "Presets: small (default, for CPU models) 100 m at 0.5 m/px = 200x200 px; paper 100 m at 0.25 m/px = "
    "400x400 px.",
    "example: hyloc bev --preset paper --k 10, then hyloc replay nclt --data DIR --session D --rate max",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc bev", formatter_class=argparse.RawDescriptionHelpFormatter,
                                description="\n\n".join(textwrap.fill(t, 100) for t in DESCRIPTION))
    p.add_argument("--preset", choices=sorted(PRESETS), help="image geometry (default small)")
    p.add_argument("--k", type=int, metavar="N", help="scans superimposed (default 10)")
    p.add_argument("--resolution", type=float, metavar="M", help="metres per pixel (overrides the preset's)")
    p.add_argument("--size", type=float, metavar="M", help="window side in metres (overrides the preset's)")
    p.add_argument("--max-gap", type=float, metavar="S", help="seconds between scans that reset the window (1.0)")
    p.add_argument("--max-jump", type=float, metavar="M", help="odometry step (m) that resets the window (5.0)")
    p.add_argument("--odom-wait", type=float, metavar="S", help="wait this long for a scan's odometry (0.5)")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(BevServiceConfig, args, {"odom_wait_s": args.odom_wait})
    # a preset given on the command line replaces the geometry; explicit flags win over both
    bev = cfg.bev.model_dump(exclude={"size_m", "resolution_m"} if args.preset else set())
    flags = {"preset": args.preset, "k": args.k, "resolution_m": args.resolution, "size_m": args.size,
             "max_gap_s": args.max_gap, "max_jump_m": args.max_jump}
    cfg.bev = build_config(BevConfig, None, {**bev, **{k: v for k, v in flags.items() if v is not None}})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    from services.bev.node import run_bev  # zenoh and numba only when it runs

    return run_bev(cfg, bus_cfg)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
