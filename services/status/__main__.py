"""`hyloc status`: live services (liveliness tokens), and message rates per key."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from services.status.config import StatusConfig
from services.status.node import run_status


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc status",
        description="List the hyloc services alive on the bus (from their liveliness tokens "
                    "hyloc/@alive/<robot>/<service>) and, for every key under hyloc/**, the message "
                    "rate, bandwidth and losses (gaps in the header seq) over a short window.")
    p.add_argument("--window", type=float, metavar="S", help="measure rates over S seconds (default 2)")
    p.add_argument("--watch", action="store_true", default=None, help="repeat every window until Ctrl-C")
    p.add_argument("--json", action="store_true", default=None, help="print one JSON object per window")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(StatusConfig, args, {"window_s": args.window, "watch": args.watch,
                                              "json_output": args.json})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    return run_status(bus_cfg, window_s=cfg.window_s, watch=cfg.watch, as_json=cfg.json_output)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
