"""Router core: the router's bus configuration and its view of who is connected.

A Zenoh session in router mode is the local rendezvous (there is no zenohd binary here); across
machines, real zenohd routers take its place (DESIGN §5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

DEFAULT_ROUTER_LISTEN = ["tcp/127.0.0.1:7447"]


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
