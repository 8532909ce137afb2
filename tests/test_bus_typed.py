"""Typed subscriptions (common/bus.py subscribe_typed): on a real loopback bus a good message arrives
decoded; garbage bytes and a wrong schema are counted in stats.bad and logged (rate-limited per key);
the service goes on receiving."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from common.bus import Bus, BusConfig, Received, TypedDecoder
from common.geometry import Pose
from common.messages import Odometry, PointCloud, PoseStamped
from tests.support.procs import free_port, wait_until


def odom(stamp_ns: int) -> Odometry:
    return Odometry(stamp_ns=stamp_ns, T_odom_base=Pose(np.array([stamp_ns * 1.0, 2.0, 3.0]),
                                                        np.array([0.0, 0.0, 0.0, 1.0])), covariance=None)


@pytest.fixture
def buses():
    """Two peers on loopback: one listens on a free port, the other connects to it."""
    port = free_port()
    a = Bus("typedsub", BusConfig(listen=[f"tcp/127.0.0.1:{port}"], connect=[]), handle_signals=False)
    b = Bus("typedpub", BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), token=False, handle_signals=False)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def test_handler_gets_decoded_messages_and_bad_ones_are_counted(buses, caplog) -> None:
    sub_bus, pub_bus = buses
    key = sub_bus.key("odom")
    got: list[tuple[Odometry, Received]] = []
    sub_bus.subscribe_typed(key, Odometry, lambda m, rec: got.append((m, rec)))
    pub = pub_bus.publisher(key)
    assert wait_until(lambda: pub._pub.matching_status.matching)
    caplog.set_level(logging.WARNING, logger="hyloc.bus")
    pub.publish(odom(1))
    pub.put_raw(b"\x93garbage")  # not a msgpack map
    pub.put_raw(PoseStamped(stamp_ns=2, T_map_base=Pose.identity()).encode())  # the wrong schema
    pub.publish(odom(3))  # and the service goes on
    assert wait_until(lambda: len(got) == 2 and sub_bus.stats.bad == 2)
    assert [m.stamp_ns for m, _ in got] == [1, 3]
    assert isinstance(got[0][0], Odometry) and got[1][0].T_odom_base.position[0] == 3.0
    assert got[0][1].key == key and got[0][1].encoding == Odometry.encoding()
    assert sub_bus.stats.totals()["in"] == 4
    info = pub_bus.service_infos(timeout=2.0)  # @info splits `in` by key: which stream a loss is on
    assert [(i["service"], i["counters"]["in"], i["received"]) for i in info] == [("typedsub", 4, {key: 4})]
    warnings = [r.getMessage() for r in caplog.records if "bad message" in r.getMessage()]
    assert len(warnings) == 1 and key in warnings[0]  # once per key within the period: no log flood
    assert "msgpack" in warnings[0]  # the DecodeError's text


def test_queued_get_skips_bad_messages_in_order(buses) -> None:
    sub_bus, pub_bus = buses
    key = sub_bus.key("lidar/points")
    sub = sub_bus.subscribe_typed(key, PointCloud, capacity=8)
    pub = pub_bus.publisher(key, block=True)
    assert wait_until(lambda: pub._pub.matching_status.matching)
    clouds = [PointCloud(stamp_ns=t, points=np.full((5, 3), t, np.float32), intensity=np.zeros(5, np.uint8),
                         ring=np.zeros(5, np.uint8)) for t in (10, 20)]
    pub.publish(clouds[0])
    pub.put_raw(b"")
    pub.put_raw(odom(15).encode())
    pub.publish(clouds[1])
    assert wait_until(lambda: len(sub) == 4)
    first = sub.get(timeout=1.0)
    second = sub.get(timeout=1.0)
    assert first is not None and second is not None
    assert [first[0].stamp_ns, second[0].stamp_ns] == [10, 20]
    np.testing.assert_array_equal(second[0].points, clouds[1].points)
    assert sub_bus.stats.bad == 2
    assert sub.get(timeout=0.05) is None  # nothing left: a timeout, not a bad message


def test_bad_message_log_is_rate_limited_per_key(caplog) -> None:
    from common.bus import ServiceStats

    now = [0.0]
    stats = ServiceStats()
    dec = TypedDecoder(Odometry.decode, stats, period_s=10.0, clock=lambda: now[0])
    caplog.set_level(logging.WARNING, logger="hyloc.bus")
    for t in (0.0, 1.0, 2.0, 10.5, 11.0):
        now[0] = t
        assert dec(Received("k/a", b"junk", "", 0)) is None
    assert dec(Received("k/b", b"junk", "", 0)) is None
    good = dec(Received("k/a", odom(7).encode(), "", 0))
    assert good is not None and good.stamp_ns == 7 and stats.bad == 6  # a good one is no bad one
    msgs = [r.getMessage() for r in caplog.records]
    assert [m.split(":")[0] for m in msgs] == ["k/a", "k/a", "k/b"]  # t=0, t=10.5 (period over), k/b's first
    assert "2 more bad on this key not logged" in msgs[1]


def test_a_hyloc_message_whose_header_does_not_parse_is_counted_unnumbered(buses, caplog) -> None:
    """Its seq cannot show what the bus lost around it, so it is counted apart: in = numbered + unnumbered."""
    sub_bus, pub_bus = buses
    key = sub_bus.key("odom")
    got: list[Received] = []
    sub_bus.subscribe(key, capacity=0, on_sample=got.append)  # raw: no typed decoder to count it bad
    pub = pub_bus.publisher(key)
    assert wait_until(lambda: pub._pub.matching_status.matching)
    caplog.set_level(logging.WARNING, logger="hyloc.bus")
    pub.publish(odom(1))
    pub.put_raw(b"\x93garbage", encoding=Odometry.encoding())  # says it is hyloc's, has no header
    pub.put_raw(b"\x81\xa6schema", encoding=Odometry.encoding())  # a header cut short
    pub.put_raw(b"\x93garbage")  # no hyloc encoding: nothing to number
    pub.publish(odom(3))
    assert wait_until(lambda: len(got) == 5)
    t = sub_bus.stats.totals()
    q = sub_bus.stats.seq.keys[key]
    assert (t["in"], t["unnumbered"], t["lost"], q.last) == (5, 2, 0, 1)
    assert t["in"] - t["unnumbered"] - 1 + t["lost"] == q.last + 1  # the one without a hyloc encoding aside
    [info] = pub_bus.service_infos(timeout=2.0)
    assert info["unnumbered"] == {key: 2} and info["counters"]["unnumbered"] == 2
    assert "unnumbered 2" in sub_bus.stats.summary("typedsub")
    warnings = [r.getMessage() for r in caplog.records if "no readable header" in r.getMessage()]
    assert len(warnings) == 1 and key in warnings[0]


def test_info_shows_each_queue_backlog_and_its_peak(buses) -> None:
    """A reader that fell behind shows in @info: what waits now and the most that ever waited."""
    sub_bus, pub_bus = buses
    key = sub_bus.key("odom")
    sub = sub_bus.subscribe(key, capacity=4, max_bytes=2**20)
    sub_bus.subscribe_typed(sub_bus.key("tf"), Odometry, lambda m, rec: None)  # no queue: not listed
    pub = pub_bus.publisher(key)
    assert wait_until(lambda: pub._pub.matching_status.matching)
    sent = [odom(i).encode() for i in range(6)]
    for p in sent:
        pub.put_raw(p)
    assert wait_until(lambda: sub_bus.stats.totals()["in"] == 6)
    assert sub.get(timeout=1.0) is not None  # the reader takes one of the four it kept
    [info] = pub_bus.service_infos(timeout=2.0)
    assert info["queued"] == {key: {"messages": 3, "bytes": sum(map(len, sent[1:4])), "peak_messages": 4,
                                    "peak_bytes": sum(map(len, sent[:4])), "capacity": 4, "max_bytes": 2**20}}
    assert info["counters"]["dropped"] == 2
    sub_bus.subscribe(key, capacity=4)  # a second queue on the same key is listed too, not merged into the first
    [info] = pub_bus.service_infos(timeout=2.0)
    assert list(info["queued"]) == [key, f"{key}#2"] and info["queued"][f"{key}#2"]["peak_messages"] == 0
