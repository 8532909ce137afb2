"""`hyloc mcl --map MAP --init gp|fixed|uniform|pose [--pose X,Y,Z,YAW]`: System 2 on the bus."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from common.errors import ConfigError
from services.mcl.node_config import MclServiceConfig


def _pose(text: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z,YAW numbers, found {text!r}") from e
    if len(v) != 4:
        raise argparse.ArgumentTypeError(f"expected 4 numbers X,Y,Z,YAW, found {len(v)}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc mcl",
        description="NDT Monte Carlo localisation (System 2). Subscribes lidar/points, odom and gp/seed; "
                    "publishes mcl/pose for every scan (status initialising/converging/localised/lost), "
                    "decimated mcl/particles and tf/map_odom; answers mcl/reset (empty payload: global "
                    "re-initialisation; a PoseSeed payload: re-initialise there). Modes: gp (seeds from "
                    "System 1 every update, Algorithm 1), fixed (the seed's mean with the paper's fixed "
                    "covariance), uniform (the paper's baseline over the explored training positions), "
                    "pose (a known start pose).")
    p.add_argument("--map", help="NDT map file from `hyloc map build`")
    p.add_argument("--expect-world", metavar="WORLD_ID",
                   help="refuse to start (exit 1) unless the map is of this world_id (e.g. System 1's model's)")
    p.add_argument("--init", choices=["gp", "fixed", "uniform", "pose"], help="initialisation mode (default gp)")
    p.add_argument("--pose", type=_pose, metavar="X,Y,Z,YAW", help="start pose for --init pose (m, rad)")
    p.add_argument("--seed", type=int, dest="rng_seed", metavar="N", help="random seed of the filter (default 0)")
    p.add_argument("--particles", type=int, metavar="N", help="nominal particle count N_sys2 (default 500)")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(MclServiceConfig, args, {"map": args.map, "expected_world_id": args.expect_world,
                                                  "rng_seed": args.rng_seed, "pose": args.pose,
                                                  "filter": {"init": args.init, "n_sys2": args.particles}})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    if not cfg.map:
        raise ConfigError("mcl: --map MAP is required (build one with `hyloc map build`)")
    from services.mcl.node import run_mcl
    return run_mcl(cfg, bus_cfg)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
