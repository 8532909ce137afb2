"""`hyloc status` core (services/status/core.py): message rates, bandwidth and seq-gap losses per key."""

from __future__ import annotations

import pytest

from services.status.core import KeyRate, RateTracker, format_rate, format_table

S = 1_000_000_000
T0 = 1_700_000_000 * S


def test_rates_per_key() -> None:
    tr = RateTracker(T0)
    for i in range(20):
        tr.add("hyloc/robot0/lidar/points", 1_000_000, seq=i)
    for i in range(200):
        tr.add("hyloc/robot0/odom", 200, seq=i)
    tr.add("other/foreign", 5)
    rates = tr.report(T0 + 2 * S)
    assert [r.key for r in rates] == sorted(["hyloc/robot0/lidar/points", "hyloc/robot0/odom", "other/foreign"])
    by = {r.key: r for r in rates}
    scan = by["hyloc/robot0/lidar/points"]
    assert (scan.messages, scan.bytes, scan.last_seq, scan.lost) == (20, 20_000_000, 19, 0)
    assert scan.hz == pytest.approx(10.0) and scan.bytes_per_s == pytest.approx(10e6)
    assert by["hyloc/robot0/odom"].hz == pytest.approx(100.0)
    assert by["hyloc/robot0/odom"].bytes_per_s == pytest.approx(20_000.0)
    foreign = by["other/foreign"]
    assert (foreign.messages, foreign.last_seq, foreign.lost) == (1, None, 0)


def test_seq_gaps_count_losses() -> None:
    tr = RateTracker(T0)
    for seq in (100, 101, 102, 105, 106, 110):  # starts mid-stream: no loss before the first seen
        tr.add("k", 10, seq)
    (r,) = tr.report(T0 + S)
    assert (r.messages, r.lost, r.last_seq) == (6, 2 + 3, 110)


def test_duplicates_and_restarts_are_not_losses() -> None:
    tr = RateTracker(T0)
    for seq in (0, 1, 2, 2, 3, 0, 1, 3):  # a duplicate, then the publisher restarts at 0
        tr.add("k", 1, seq)
    (r,) = tr.report(T0 + S)
    assert r.lost == 1  # only 1 -> 3 after the restart
    assert r.last_seq == 3


def test_losses_are_per_key() -> None:
    tr = RateTracker(T0)
    for seq in (0, 1, 2):
        tr.add("a", 1, seq)
    for seq in (0, 10):
        tr.add("b", 1, seq)
    by = {r.key: r for r in tr.report(T0 + S)}
    assert (by["a"].lost, by["b"].lost) == (0, 9)


def test_report_without_time_or_messages() -> None:
    tr = RateTracker(T0)
    assert tr.report(T0 + S) == []
    tr.add("k", 1, 0)
    (r,) = tr.report(T0)  # zero elapsed time does not divide by zero
    assert r.hz > 0


def test_format_rate_and_table() -> None:
    assert format_rate(12) == "12 B/s"
    assert format_rate(1_500) == "1.5 kB/s"
    assert format_rate(10.5e6) == "10.5 MB/s"
    assert format_rate(2e9) == "2.0 GB/s"
    rates = [KeyRate("hyloc/robot0/lidar/points", 20, 20_000_000, 10.0, 10e6, 19, 3),
             KeyRate("hyloc/robot0/odom", 200, 40_000, 100.0, 20e3, 199, 0)]
    text = format_table([("robot0", "mcl"), ("robot0", "replayer")], rates, 2.0)
    assert "services alive (2):" in text and "robot0/mcl" in text
    assert "keys over the last 2.0 s (2):" in text
    scan_line = next(line for line in text.splitlines() if "lidar/points" in line)
    assert "10.0 Hz" in scan_line and "10.0 MB/s" in scan_line and "3 lost" in scan_line
    odom_line = next(line for line in text.splitlines() if "odom" in line)
    assert "lost" not in odom_line
    empty = format_table([], [], 1.0)
    assert "(none)" in empty and "(no messages)" in empty


def test_table_shows_what_each_service_publishes_and_subscribes() -> None:
    from services.status.core import format_table

    infos = [{"service": "mcl", "robot": "robot0", "pid": 42, "publishes": ["hyloc/robot0/mcl/pose"],
              "subscribes": ["hyloc/robot0/lidar/points", "hyloc/robot0/odom"],
              "counters": {"in": 10, "out": 3, "dropped": 0, "bad": 1}}]
    text = format_table([("robot0", "mcl"), ("robot0", "router")], [], 1.0, infos)
    assert "robot0/mcl  pid 42  in 10 out 3 dropped 0 bad 1" in text
    assert "publishes mcl/pose; subscribes lidar/points, odom" in text
    assert "  robot0/router" in text  # alive, but did not answer: still listed
    assert "queued" not in text  # a service that says nothing of its queues (an older one) gets no line


def test_table_shows_a_queue_that_fell_behind() -> None:
    mib = 2**20
    q = {"messages": 3, "bytes": 3 * mib, "peak_messages": 40, "peak_bytes": 50 * mib, "capacity": 64,
         "max_bytes": 512 * mib}
    idle = dict(q, messages=0, bytes=0, peak_messages=0, peak_bytes=0)
    infos = [{"service": "record", "robot": "robot0", "pid": 7, "counters": {},
              "queued": {"hyloc/robot0/**": q, "hyloc/robot0/odom": idle}}]
    text = format_table([("robot0", "record")], [], 1.0, infos)
    assert "queued ** 3 msgs 3.0 MiB now, peak 40 msgs 50.0 of 512 MiB" in text
    assert "odom" not in text  # a queue that never held a message is not listed
