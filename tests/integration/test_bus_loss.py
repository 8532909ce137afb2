"""What the bus loses on the way is counted, not silent (common/bus.py, common/seq_gaps.py).

A Zenoh router closes the transport to a receiver that does not read for `wait_before_close` (Zenoh's default
5 s; 0.3 s here, set on `hyloc router --cfg`) and what it held is gone; the receiver reconnects and goes on, and
no Zenoh API tells it. The test makes that happen for real: a subscriber's callback stalls 1.5 s once while a
publisher sends BLOCK messages through the router. The receiving service then counts every message either
received or `lost` (from the gaps in the publisher's header seq), in its stats, its `@info` (what `hyloc status`
shows, per key) and a warning in its log.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from common import topics
from common.bus import Bus, BusConfig, Received, wait_for_subscribers
from common.messages import PointCloud
from tests.support.procs import free_port, hyloc

pytestmark = pytest.mark.integration
SENT = 4000
STALL_AT, STALL_S = 200, 1.5
WAIT_BEFORE_CLOSE_US = 300_000


POINTS = np.random.default_rng(0).normal(size=(1000, 3)).astype(np.float32)


def scan(i: int) -> PointCloud:
    # ~14 KB on the wire: the stall's backlog (tens of MB) overflows the loopback socket buffers and the router's
    # queue to the stalled receiver
    return PointCloud(stamp_ns=i + 1, points=POINTS, intensity=np.zeros(len(POINTS), np.uint8),
                      ring=np.zeros(len(POINTS), np.uint8))


def test_a_transport_the_router_closes_shows_as_lost_messages(caplog: pytest.LogCaptureFixture) -> None:
    port = free_port()
    r = hyloc("router", "--listen", f"tcp/127.0.0.1:{port}", "--cfg",
              f"transport/link/tx/queue/congestion_control/block/wait_before_close:{WAIT_BEFORE_CLOSE_US}",
              port=port, env={"HYLOC_CONNECT": "", "RUST_LOG": "warn"}, name="router")
    try:
        r.wait_for("router: listening")
        conn = BusConfig.model_validate({"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]})
        caplog.set_level(logging.WARNING, logger="hyloc.bus")
        seen: list[int] = []

        def stall_once(rec: Received) -> None:
            seen.append(1)
            if len(seen) == STALL_AT:
                time.sleep(STALL_S)  # Zenoh's receive thread blocked: the router's queue to us fills

        with Bus("lossy", conn, handle_signals=False) as sub_bus, \
                Bus("sender", conn, token=False, handle_signals=False) as pub_bus:
            key = sub_bus.key(topics.LIDAR_POINTS)
            sub_bus.subscribe(key, capacity=0, on_sample=stall_once)
            pub = pub_bus.publisher(key, block=True)
            assert wait_for_subscribers(pub_bus, key, 10.0)
            for i in range(SENT):
                pub.publish(scan(i))
                if i % 100 == 99:
                    time.sleep(0.005)  # a paced stream, as a sensor's, so the reconnected transport gets some
            # then a message every 0.1 s until one reaches us after the reconnection (however long that takes
            # on a loaded machine) and shows any gap before it
            sent, deadline = SENT, time.monotonic() + 30
            while time.monotonic() < deadline and sub_bus.stats.seq.keys[key].last < SENT:
                pub.publish(scan(sent))
                sent += 1
                time.sleep(0.1)
            time.sleep(0.5)  # the publisher has stopped: nothing is in flight when the counters are read
            t = sub_bus.stats.totals()
            [info] = [i for i in pub_bus.service_infos(timeout=2.0) if i["service"] == "lossy"]
    finally:
        r.stop()
    closed = [ln for ln in r.output().splitlines() if "Closing transport" in ln]
    q = sub_bus.stats.seq.keys[key]
    print(f"received {t['in']}, lost {t['lost']} of {q.last + 1} ({q}; {sent} sent); router: {closed[:1]}")
    assert closed, "the router did not close the transport: the stall did not reproduce the loss\n" + r.output()[-2000:]
    assert q.last >= SENT, q  # one came after the reconnection
    # every message up to the last received was received or counted lost: one delivered twice counts once, one
    # delivered late is taken off lost (common.seq_gaps), one whose header did not parse is counted `unnumbered`
    # (a CI run saw in + lost one over the messages sent, with no duplicate, late or restart; not reproduced)
    assert t["lost"] > 0 and t["in"] - t["unnumbered"] - q.duplicates + t["lost"] == q.last + 1, (t, q)
    assert info["counters"]["lost"] == t["lost"] and info["lost"] == {key: t["lost"]}
    assert info["unnumbered"] == ({key: t["unnumbered"]} if t["unnumbered"] else {})
    warned = [rec.getMessage() for rec in caplog.records if "lost on the way" in rec.getMessage()]
    assert warned and key in warned[0], warned
