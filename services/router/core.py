"""Router core: the router's bus configuration and its view of who is connected.

A Zenoh session in router mode is the local rendezvous (there is no zenohd binary here); across
machines, real zenohd routers take its place (DESIGN §5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

DEFAULT_ROUTER_LISTEN = ["tcp/127.0.0.1:7447"]
ZENOH_ROUTER_LISTEN = ["tcp/[::]:7447"]  # Zenoh's own default for a router: every interface


def listen_endpoints(value: Any) -> list[str]:
    """The router's listen endpoints from Zenoh's `listen/endpoints` value: a list, or Zenoh's per-mode map
    (`{router: [...], peer: [...]}`), or null (Zenoh's default)."""
    if isinstance(value, dict):
        value = value.get("router")
    return list(ZENOH_ROUTER_LISTEN) if value is None else [str(v) for v in value]


@dataclass
class ConnectionTracker:
    """Tracks which session ids have been seen connected (for the exit summary)."""

    seen: set[str] = field(default_factory=set)
    now: set[str] = field(default_factory=set)

    def update(self, zids: list[str]) -> tuple[set[str], set[str]]:
        """Record the currently connected ids; returns (joined, left) since the last update."""
        current = set(zids)
        joined, left = current - self.now, self.now - current
        self.now = current
        self.seen |= current
        return joined, left
