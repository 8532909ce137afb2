"""`hyloc status`: live services (liveliness tokens), and message rates per key."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict

from common import topics
from common.bus import Bus, add_bus_arguments, bus_config_from_args
from common.cli_support import add_common_arguments, run_main
from common.errors import DecodeError
from common.messages import parse_encoding, peek_header
from services.status.core import RateTracker, format_table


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
    with Bus("status", bus_cfg, token=False) as bus:
        tracker = RateTracker(time.time_ns())

        def on_sample(rec) -> None:  # type: ignore[no-untyped-def]
            seq = None
            if parse_encoding(rec.encoding) is not None:
                with contextlib.suppress(DecodeError):  # a bad header is counted as a message all the same
                    seq = peek_header(rec.payload)["seq"]
            tracker.add(rec.key, len(rec.payload), seq)

        bus.subscribe(topics.ALL_KEYS, capacity=0, on_sample=on_sample)
        while True:
            if bus.wait(args.window):
                break
            services = bus.alive_services(timeout=1.0)
            rates = tracker.report(time.time_ns())
            if args.json:
                print(json.dumps({"services": [f"{r}/{s}" for r, s in services],
                                  "keys": [asdict(r) for r in rates]}), flush=True)
            else:
                print(format_table(services, rates, args.window), flush=True)
            if not args.watch:
                break
            tracker = RateTracker(time.time_ns())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
