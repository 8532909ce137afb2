"""The router's config: it has no settings beyond the `bus` section of --config FILE.

An empty ServiceConfig still refuses (with the file and key named) any other key a file gives, e.g. a
misplaced `listen` that belongs under `bus` and would otherwise be ignored in silence.
"""

from __future__ import annotations

from common.config import ServiceConfig


class RouterConfig(ServiceConfig):
    """No fields: every key of --config FILE outside `bus` is an error."""
