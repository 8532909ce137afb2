"""Router node: a Zenoh session in router mode that logs who connects and leaves."""

from __future__ import annotations

from common.bus import Bus, BusConfig
from common.log import get_logger
from services.router.core import ConnectionTracker

log = get_logger("router")


def run_router(bus_cfg: BusConfig) -> int:
    """Serve until SIGINT/SIGTERM."""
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
        print(f"router: done: {len(tracker.seen)} sessions seen, {len(tracker.now)} connected at exit", flush=True)
    return 0
