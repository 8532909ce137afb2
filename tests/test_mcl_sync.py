"""Pairing of scans with odometry and seeds in the MCL node (common.stamp_sync)."""

from __future__ import annotations

import threading
import time

import numpy as np

from common.geometry import euler_to_matrix, make_transform
from common.stamp_sync import OdometryBuffer, SeedBuffer


def T(x: float, yaw: float) -> np.ndarray:
    return make_transform(euler_to_matrix(0.0, 0.0, yaw), np.array([x, 0.0, 0.0]))


def test_odometry_exact_and_interpolated() -> None:
    b = OdometryBuffer()
    for i in range(5):
        assert b.add(i * 10_000_000, T(float(i), 0.1 * i))
    np.testing.assert_allclose(b.at(20_000_000), T(2.0, 0.2))
    mid = b.at(25_000_000)
    assert mid is not None
    np.testing.assert_allclose(mid, T(2.5, 0.25), atol=1e-12)
    assert b.at(41_000_000) is None  # newer than the newest sample: not yet known
    assert b.at(-1) is None


def test_odometry_out_of_order_is_counted_and_same_stamp_replaces() -> None:
    b = OdometryBuffer()
    b.add(100, T(1.0, 0.0))
    assert not b.add(50, T(9.0, 0.0))
    assert b.out_of_order == 1
    b.add(100, T(2.0, 0.0))  # the scan's own sample at the same instant
    np.testing.assert_allclose(b.at(100), T(2.0, 0.0))


def test_odometry_buffer_is_bounded() -> None:
    b = OdometryBuffer(capacity=3)
    for i in range(10):
        b.add(i, T(float(i), 0.0))
    assert b.at(6) is None and b.at(7) is not None


def test_seed_exact_newest_and_wait() -> None:
    s: SeedBuffer[str] = SeedBuffer(capacity=3)
    s.add(10, "a")
    s.add(30, "c")
    s.add(20, "b")
    assert s.exact(20) == "b" and s.exact(25) is None
    assert s.newest_not_after(25) == "b" and s.newest_not_after(5) is None and s.newest_not_after(99) == "c"
    s.add(40, "d")  # evicts the oldest
    assert s.exact(10) is None and s.exact(40) == "d"

    def later() -> None:
        time.sleep(0.1)
        s.add(50, "e")

    threading.Thread(target=later).start()
    t0 = time.monotonic()
    assert s.wait_exact(50, 2.0) == "e"
    assert time.monotonic() - t0 < 1.5
    assert s.wait_exact(60, 0.05) is None


def test_wait_at_returns_as_soon_as_the_odometry_arrives_or_none_after_the_timeout() -> None:
    buf = OdometryBuffer()
    buf.add(100, np.eye(4))
    threading.Timer(0.05, buf.add, (300, T(2.0, 0.0))).start()
    t0 = time.monotonic()
    got = buf.wait_at(200, timeout_s=5.0)  # arrives after 0.05 s: interpolated between 100 and 300
    assert got is not None and abs(got[0, 3] - 1.0) < 1e-9
    assert time.monotonic() - t0 < 1.0
    t0 = time.monotonic()
    assert buf.wait_at(400, timeout_s=0.1) is None
    assert 0.09 <= time.monotonic() - t0 < 1.0
