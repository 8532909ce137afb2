"""`hyloc router [--listen EP]`: the local Zenoh router on tcp/127.0.0.1:7447."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from services.router.config import RouterConfig
from services.router.core import DEFAULT_ROUTER_LISTEN
from services.router.node import run_router


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc router",
        description="Run a Zenoh session in router mode: the rendezvous every hyloc service connects to "
                    "on this machine (default tcp/127.0.0.1:7447, loopback only). Services may start "
                    "before or after it; they connect when it appears. Stop with Ctrl-C. Secured: --bus-config "
                    "config/zenoh/router_secure.json5 --dictionary-file USERS (README, Deployment and security).")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(RouterConfig, args, {})  # refuses keys outside `bus`: the router reads nothing else
    # a Zenoh file (the secured router's) says where to listen; only without one the loopback default applies
    own = {} if args.bus_config or os.environ.get("ZENOH_CONFIG") else {"listen": DEFAULT_ROUTER_LISTEN,
                                                                        "connect": []}
    bus_cfg = resolve_bus(args, mode="router", **own)
    if maybe_dump(cfg, args, bus_cfg):  # an empty RouterConfig: the dump is the bus section alone
        return 0
    return run_router(bus_cfg)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
