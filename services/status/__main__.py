"""`hyloc status`: live services (liveliness tokens), and message rates per key."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from common.bus import add_bus_arguments, bus_config_from_args
from common.cli_support import add_common_arguments, run_main
from services.status.node import run_status


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc status",
        description="List the hyloc services alive on the bus (from their liveliness tokens "
                    "hyloc/@alive/<robot>/<service>) and, for every key under hyloc/**, the message "
                    "rate, bandwidth and losses (gaps in the header seq) over a short window.")
    p.add_argument("--window", type=float, default=2.0, metavar="S", help="measure rates over S seconds")
    p.add_argument("--watch", action="store_true", help="repeat every window until Ctrl-C")
    p.add_argument("--json", action="store_true", help="print one JSON object per window")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    bus_cfg = bus_config_from_args(args)
    if args.dump_config:
        print(json.dumps({"window": args.window, "watch": args.watch, "bus": bus_cfg.model_dump()}, indent=2))
        return 0
    return run_status(bus_cfg, window_s=args.window, watch=args.watch, as_json=args.json)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
