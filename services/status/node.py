"""Status node: watch the bus for a window and report services and key rates."""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import asdict

from common import topics
from common.bus import Bus, BusConfig, Received
from common.errors import DecodeError
from common.messages import parse_encoding, peek_header
from services.status.core import RateTracker, format_table


def run_status(bus_cfg: BusConfig, *, window_s: float, watch: bool, as_json: bool) -> int:
    """Print one report per window (once, or until SIGINT/SIGTERM with watch)."""
    with Bus("status", bus_cfg, token=False) as bus:
        tracker = RateTracker(time.time_ns())

        def on_sample(rec: Received) -> None:
            seq = None
            if parse_encoding(rec.encoding) is not None:
                with contextlib.suppress(DecodeError):  # a bad header is counted as a message all the same
                    seq = peek_header(rec.payload)["seq"]
            tracker.add(rec.key, len(rec.payload), seq)

        bus.subscribe(topics.ALL_KEYS, capacity=0, on_sample=on_sample)
        while True:
            if bus.wait(window_s):
                break
            rates = tracker.report(time.time_ns())
            services = bus.alive_services(timeout=1.0)
            infos = bus.service_infos(timeout=1.0)
            if as_json:
                print(json.dumps({"services": [f"{r}/{s}" for r, s in services], "infos": infos,
                                  "keys": [asdict(r) for r in rates]}), flush=True)
            else:
                print(format_table(services, rates, window_s, infos), flush=True)
            if not watch:
                break
            tracker = RateTracker(time.time_ns())
    return 0
