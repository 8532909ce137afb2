"""A test process publishing `mixed_messages` on the bus (one Publisher per key, BLOCK for clouds).

python -m tests.support.publisher --count 2000 --seed 0 [--rate HZ] [--wait-key KEY]
"""

from __future__ import annotations

import argparse
import sys
import time

from common import topics
from common.bus import Bus, add_bus_arguments, bus_config_from_args, wait_for_subscribers
from tests.support.mixed import mixed_messages


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--count", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=0.0, help="messages/s; 0 = as fast as possible")
    p.add_argument("--wait-s", type=float, default=10.0)
    add_bus_arguments(p)
    args = p.parse_args()
    with Bus("publisher", bus_config_from_args(args)) as bus:
        pubs = {}
        first = topics.key(topics.LIDAR_POINTS, bus.robot)
        if not wait_for_subscribers(bus, first, args.wait_s):
            print("publisher: no subscriber", flush=True)
            return 3
        print("publisher: started", flush=True)
        t0 = time.monotonic()
        sent = 0
        for i, (key, msg) in enumerate(mixed_messages(args.count, args.seed, bus.robot)):
            if bus.stop.is_set():
                break
            if key not in pubs:
                pubs[key] = bus.publisher(key, block=True)
            pubs[key].publish(msg)
            sent += 1
            if args.rate > 0:
                delay = t0 + (i + 1) / args.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        print(f"publisher: done: sent {sent}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
