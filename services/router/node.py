"""Router node: a Zenoh session in router mode that logs who connects and leaves."""

from __future__ import annotations

import json

from common.bus import Bus, BusConfig, zenoh_config
from common.log import get_logger
from services.router.core import ConnectionTracker, listen_endpoints

log = get_logger("router")


def run_router(bus_cfg: BusConfig) -> int:
    """Serve until SIGINT/SIGTERM."""
    tracker = ConnectionTracker()
    with Bus("router", bus_cfg) as bus:
        conf = zenoh_config(bus_cfg)
        listen = listen_endpoints(json.loads(conf.get_json("listen/endpoints")))
        auth = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
        acl = json.loads(conf.get_json("access_control/enabled"))
        print(f"router: listening on {', '.join(listen)} (zid {bus.session.info.zid()}; authentication "
              f"{'on' if auth else 'off'}, access control {'on' if acl else 'off'})", flush=True)
        while not bus.wait(0.5):
            info = bus.session.info
            joined, left = tracker.update([str(z) for z in info.peers_zid()] + [str(z) for z in info.routers_zid()])
            for z in sorted(joined):
                log.debug("session %s connected", z)
            for z in sorted(left):
                log.debug("session %s left", z)
        print(f"router: done: {len(tracker.seen)} sessions seen, {len(tracker.now)} connected at exit", flush=True)
    return 0
