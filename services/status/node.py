"""Status node: watch the bus for a window and report services and key rates."""

from __future__ import annotations

import json
import time
from dataclasses import asdict

from common import topics
from common.bus import Bus, BusConfig, Received, TypedDecoder
from common.messages import parse_encoding, peek_header
from services.status.core import RateTracker, format_table


def run_status(bus_cfg: BusConfig, *, window_s: float, watch: bool, as_json: bool) -> int:
    """Print one report per window (once, or until SIGINT/SIGTERM with watch)."""
    with Bus("status", bus_cfg, token=False) as bus:
        tracker = RateTracker(time.time_ns())

        header = TypedDecoder(peek_header, bus.stats)  # a bad header: counted bad, logged rate-limited

        def on_sample(rec: Received) -> None:
            head = header(rec) if parse_encoding(rec.encoding) is not None else None
            # a message with a bad header is still a message on its key: its rate counts it
            tracker.add(rec.key, len(rec.payload), None if head is None else head["seq"])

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
