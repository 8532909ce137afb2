"""Command-line plumbing every `hyloc` command shares: common flags and the one place errors
become exit code 1."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from pydantic import BaseModel

from common.config import build_config, dump_config
from common.errors import HylocError
from common.log import get_logger, setup_logging

log = get_logger("cli")
C = TypeVar("C", bound=BaseModel)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """--config, --dump-config and --log-level, accepted by every command."""
    g = parser.add_argument_group("configuration")
    g.add_argument("--config", metavar="FILE", help="JSON or TOML file with config values (see --dump-config)")
    g.add_argument("--dump-config", action="store_true",
                   help="print the effective configuration as JSON and exit")
    g.add_argument("--log-level", default=None, metavar="LEVEL",
                   help="DEBUG, INFO (default, or $HYLOC_LOG), WARNING, ERROR")


def resolve_config(model: type[C], args: argparse.Namespace, overrides: dict[str, Any]) -> C:
    """Build the config from defaults, --config FILE and the flags given on the command line."""
    return build_config(model, getattr(args, "config", None), overrides)


def maybe_dump(cfg: BaseModel, args: argparse.Namespace) -> bool:
    """Print the config and return True when --dump-config was given."""
    if getattr(args, "dump_config", False):
        print(dump_config(cfg))
        return True
    return False


def run_main(fn: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """Run a command's main; a HylocError becomes a one-line message on stderr and exit code 1."""
    setup_logging()
    try:
        return fn(argv)
    except HylocError as e:
        print(f"hyloc: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
