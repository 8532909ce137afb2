"""`hyloc record -o FILE.mcap [--keys 'hyloc/**']`: record bus messages to MCAP, bytes as received."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from services.recorder.config import RecorderConfig


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc record",
        description="Record every message on the bus (default key expression hyloc/**) to an MCAP "
                    "file, byte-identical, one channel per key, zstd chunks flushed twice a second so a "
                    "killed recorder loses at most the last second (then: hyloc recording recover). "
                    "Stop with Ctrl-C or SIGTERM; the summary line counts recorded and dropped messages.")
    p.add_argument("-o", "--output", help="MCAP file to write (default recordings/hyloc.mcap)")
    p.add_argument("--keys", nargs="+", metavar="KEYEXPR", help="key expressions to record (default hyloc/**)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(RecorderConfig, args, {"output": args.output, "keys": args.keys,
                                                "duration_s": args.duration})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    from services.recorder.node import run_recorder
    return run_recorder(cfg, bus_cfg)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
