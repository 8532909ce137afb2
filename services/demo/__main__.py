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
        description="Simulate a campus in the NCLT format, start the hyloc services on a private loopback "
                    "bus, replay a test session through them, record every message to MCAP and report. "
                    "Steps whose parts are not built yet are listed and skipped.")
    p.add_argument("--out", help="working folder (default out/demo)")
    p.add_argument("--preset", choices=["tiny", "small", "campus"], help="simulator preset (default small)")
    p.add_argument("--session", help="test session to replay (default 2012-02-12)")
    p.add_argument("--duration", type=float, help="seconds of the session to replay (default 60)")
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(DemoConfig, args, {"out": args.out, "preset": args.preset, "session": args.session,
                                            "duration_s": args.duration})
    if maybe_dump(cfg, args):
        return 0
    from services.cli import available
    from services.demo.runner import run_demo
    return run_demo(cfg, set(available()))


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
