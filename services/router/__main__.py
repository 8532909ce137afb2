"""`hyloc router [--listen EP]`: the local Zenoh router on tcp/127.0.0.1:7447."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.bus import Bus, add_bus_arguments, bus_config_from_args
from common.cli_support import add_common_arguments, run_main
from common.log import get_logger
from services.router.core import DEFAULT_ROUTER_LISTEN, ConnectionTracker

log = get_logger("router")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc router",
        description="Run a Zenoh session in router mode: the rendezvous every hyloc service connects to "
                    "on this machine (default tcp/127.0.0.1:7447, loopback only). Services may start "
                    "before or after it; they connect when it appears. Stop with Ctrl-C.")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    bus_cfg = bus_config_from_args(args, mode="router", listen=DEFAULT_ROUTER_LISTEN, connect=[])
    if args.dump_config:
        print(bus_cfg.model_dump_json(indent=2))
        return 0
    tracker = ConnectionTracker()
    with Bus("router", bus_cfg) as bus:
        print(f"router: listening on {', '.join(bus_cfg.listen)} ({bus.endpoints()})", flush=True)
        while not bus.wait(0.5):
            info = bus.session.info
            joined, left = tracker.update([str(z) for z in info.peers_zid()] + [str(z) for z in info.routers_zid()])
            for z in sorted(joined):
                log.debug("session %s connected", z)
            for z in sorted(left):
                log.debug("session %s left", z)
        print(f"router: done: {len(tracker.seen)} sessions seen, {len(tracker.now)} connected at exit",
              flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
