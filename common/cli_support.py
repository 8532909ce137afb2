"""Command-line plumbing every `hyloc` command shares: common flags, flags -> config, and the one place
errors become exit code 1 and --log-level is applied.

A command's flags map to its pydantic config through `resolve_config` (defaults <- --config FILE <-
flags); a bus command's bus flags to its BusConfig through `resolve_bus` (the `bus` section of the same
file). `--dump-config` prints both, in the shape --config FILE reads back.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import BaseModel

from common.config import build_config, read_config_file
from common.errors import ConfigError, HylocError
from common.log import get_logger, setup_logging

if TYPE_CHECKING:
    from common.bus import BusConfig

log = get_logger("cli")
C = TypeVar("C", bound=BaseModel)
LOG_LEVELS = ("debug", "info", "warning", "error")
BUS_SECTION = "bus"


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """--config, --dump-config and --log-level, accepted by every command."""
    g = parser.add_argument_group("configuration")
    g.add_argument("--config", metavar="FILE", help="JSON or TOML file with config values (see --dump-config)")
    g.add_argument("--dump-config", action="store_true",
                   help="print the effective configuration as JSON and exit")
    g.add_argument("--log-level", type=str.lower, choices=LOG_LEVELS, default=None, metavar="LEVEL",
                   help="debug, info (default, or $HYLOC_LOG), warning, error")


def _is_bus_command(args: argparse.Namespace) -> bool:
    return hasattr(args, "connect")  # common.bus.add_bus_arguments was called


def resolve_config(model: type[C], args: argparse.Namespace, overrides: dict[str, Any]) -> C:
    """Build the config from defaults, --config FILE and the flags given on the command line.

    `overrides` maps config keys to flag values (None: flag not given); a nested model's keys go in a
    nested dict. A bus command's file may hold a `bus` section: `resolve_bus` reads that.
    """
    elsewhere = (BUS_SECTION,) if _is_bus_command(args) else ()
    return build_config(model, getattr(args, "config", None), overrides, elsewhere=elsewhere)


def resolve_bus(args: argparse.Namespace, **defaults: Any) -> BusConfig:
    """The BusConfig of a bus command: flags > env > the `bus` section of --config FILE > `defaults`."""
    from common.bus import bus_config_from_args  # zenoh only for bus commands

    file = getattr(args, "config", None)
    section: Any = read_config_file(file).get(BUS_SECTION) if file else None
    if section is not None and not isinstance(section, dict):
        raise ConfigError(f"{file}: {BUS_SECTION}: expected an object, found {type(section).__name__}")
    where = f"{file}: {BUS_SECTION} (or bus flags)" if section else "bus flags"
    return bus_config_from_args(args, file_data=section, where=where, **defaults)


def config_json(cfg: BaseModel | None, bus: BaseModel | None = None) -> str:
    """The effective config as indented JSON; a bus command's BusConfig as its `bus` section."""
    data: dict[str, Any] = cfg.model_dump(mode="json") if cfg is not None else {}
    if bus is not None:
        data[BUS_SECTION] = bus.model_dump(mode="json", exclude_none=True)
    return json.dumps(data, indent=2, sort_keys=True)


def maybe_dump(cfg: BaseModel | None, args: argparse.Namespace, bus: BaseModel | None = None) -> bool:
    """Print the config (and the bus section) and return True when --dump-config was given."""
    if getattr(args, "dump_config", False):
        print(config_json(cfg, bus))
        return True
    return False


def log_level_of(argv: Sequence[str]) -> str | None:
    """The --log-level given in `argv` (before a `--`), if it is a known level; an unknown one is left
    for the command's own parser to reject with its usage."""
    level = None
    for i, a in enumerate(argv):
        if a == "--":
            break
        if a == "--log-level" and i + 1 < len(argv):
            level = argv[i + 1]
        elif a.startswith("--log-level="):
            level = a.partition("=")[2]
    return level.lower() if level and level.lower() in LOG_LEVELS else None


def run_main(fn: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """Run a command's main; a HylocError becomes a one-line message on stderr and exit code 1, a reader
    that closed stdout (a pipe into head) exit code 141 without a traceback.

    --log-level is applied here, before the command parses anything, so it also covers what happens
    while its config is resolved."""
    setup_logging(log_level_of(list(sys.argv[1:] if argv is None else argv)))
    try:
        return fn(argv)
    except HylocError as e:
        print(f"hyloc: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader went away (`hyloc x --dump-config | head`): it has what it wanted. Point stdout at
        # /dev/null so the interpreter's final flush does not raise again, and exit as a SIGPIPE'd tool does.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 128 + 13
