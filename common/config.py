"""Validated service configuration: one pydantic model per service.

A config comes from the model's defaults, then an optional `--config FILE` (JSON or TOML),
then command-line overrides. Invalid values raise `ConfigError` naming the file and key.
`--dump-config` prints the effective config as JSON; results save it beside themselves.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from common.errors import ConfigError


class ServiceConfig(BaseModel):
    """Base for service configs: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


C = TypeVar("C", bound=BaseModel)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON or TOML config file into a dict; ConfigError naming the file on failure."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config file ({e.strerror})") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from e
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{p}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'}: {e}") from e
    except RecursionError as e:  # e.g. [[[[...: the parsers recurse per nesting level
        raise ConfigError(f"{p}: nested too deeply to be a config file ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a JSON/TOML object at the top level, found {type(data).__name__}")
    return data


def deep_update(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`base` with `over` laid over it, nested dicts merged key by key; unlike merge_overrides every value of
    `over`, None too, is taken (a config file's null sets the field to null)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def merge_overrides(data: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`data` with `overrides` laid over it, nested dicts merged key by key (a nested model's flag, e.g.
    {"filter": {"init": "pose"}}, keeps the file's other filter keys); None means "flag not given"."""
    out = dict(data)
    for k, v in overrides.items():
        if v is None:
            continue
        if isinstance(v, dict):
            base = out.get(k)
            merged = merge_overrides(base if isinstance(base, dict) else {}, v)
            # a section whose flags were all not given adds nothing; an explicitly empty one ({}) is kept:
            # "this section, with its defaults" (e.g. a preset's `yard: {}`)
            if merged or isinstance(base, dict) or not v:
                out[k] = merged
            continue
        out[k] = v
    return out


def build_config(model: type[C], file: str | Path | None = None, overrides: dict[str, Any] | None = None,
                 *, elsewhere: tuple[str, ...] = ()) -> C:
    """Defaults <- file <- overrides (None values in overrides are ignored: flag not given).

    `elsewhere`: top-level keys of the file that another model reads (the `bus` section of a bus command).
    """
    data: dict[str, Any] = read_config_file(file) if file else {}
    for k in elsewhere:
        data.pop(k, None)
    data = merge_overrides(data, overrides or {})
    try:
        return model.model_validate(data)
    except ValidationError as e:
        where = str(file) if file else "command line"
        raise ConfigError(f"{where}: invalid {model.__name__}: {validation_fields(e)}") from e


def validation_fields(e: ValidationError, prefix: str = "") -> str:
    """Each invalid key of a pydantic error with its reason and the value found, on one line:
    `key.sub: reason (found value); ...` (the one format every config error of hyloc uses)."""
    return "; ".join(f"{prefix}{'.'.join(str(x) for x in err['loc']) or '<root>'}: {err['msg']} "
                     f"(found {err.get('input')!r})" for err in e.errors())


def dump_config(cfg: BaseModel) -> str:
    """The effective config as indented JSON (what `--dump-config` prints and results store)."""
    return json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True)
