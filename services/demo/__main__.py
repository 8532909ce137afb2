"""`hyloc demo`: the whole job on the built-in simulated world (as far as it is built)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.cli_support import add_common_arguments, maybe_dump, resolve_config, run_main
from services.demo.core import DemoConfig


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc demo",
        description="The whole pipeline on a built-in simulated world: simulate it in the NCLT format (cached), "
                    "build the NDT map (cached), find or train System 1 (cached; a model of the built-in world "
                    "ships in models/), start router, recorder, bev, gp serve and mcl --init gp as separate "
                    "processes on a private loopback bus, replay a test session under --lockstep with kidnaps "
                    "(the scans jump elsewhere, odometry stays continuous), record every message to MCAP, and "
                    "report: time to localise, errors, and for each kidnap the updates to detect it (lost) and "
                    "to re-localise from System 1.")
    p.add_argument("--out", help="working folder (default out/demo)")
    p.add_argument("--preset", choices=["tiny", "small", "campus", "yard"], help="simulator preset (default small)")
    p.add_argument("--session", help="test session to replay (default 2012-02-12)")
    p.add_argument("--duration", type=float, help="seconds of the session to replay (default 60)")
    p.add_argument("--kidnaps", type=int, help="kidnaps during the replay (default 2)")
    p.add_argument("--kidnap", nargs="+", metavar="AT:TO", dest="kidnap_at",
                   help="explicit kidnaps, seconds of the session (instead of --kidnaps spread evenly)")
    p.add_argument("--sim-config", metavar="FILE", help="--config FILE for `hyloc sim` (e.g. longer sessions)")
    p.add_argument("--model", help="System 1 model to serve (default: cached, shipped, or trained now)")
    p.add_argument("--train-config", metavar="FILE", help="--config FILE for `hyloc gp train` if it trains")
    p.add_argument("--system1", choices=["gp", "ground_truth"],
                   help="seeds from the real System 1 (gp, default) or ground truth + noise (a test tool)")
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(DemoConfig, args, {"out": args.out, "preset": args.preset, "session": args.session,
                                            "duration_s": args.duration, "kidnaps": args.kidnaps,
                                            "model": args.model,
                                            "train_config": args.train_config, "system1": args.system1,
                                            "kidnap_at": args.kidnap_at, "sim_config": args.sim_config})
    if maybe_dump(cfg, args):
        return 0
    from services.cli import available
    from services.demo.runner import run_demo
    return run_demo(cfg, set(available()))


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
