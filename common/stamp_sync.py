"""Pairing of scans with odometry and seeds by stamp (DESIGN §6), for the bev and mcl nodes. Pure, thread-safe.

- Odometry: the replayer sends a sample at every scan's exact stamp (before the scan); live, the
  pose at the scan stamp is interpolated between the bracketing 100 Hz samples.
- Seeds: scan t pairs with the seed whose source_stamp_ns is t; when that one does not come within
  the node's wait, with the newest seed not newer than t (live operation).
"""

from __future__ import annotations

import bisect
import logging
import threading
from collections import deque
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from common.geometry import interpolate_transforms

F64 = NDArray[np.float64]
S = TypeVar("S")


class OdometryBuffer:
    """The last `capacity` odometry samples (stamp_ns, T_odom_base), in stamp order.

    A sample older than the newest is out of order: dropped and counted. One more than `jump_back_s` older
    is a time jump backwards (a restarted clock or replay): the buffer starts again from it (counted in
    time_jumps_back), else the new timeline's scans would be paired with the old one's poses at their stamps,
    or with none at all."""

    def __init__(self, capacity: int = 4096, jump_back_s: float = 1.0) -> None:
        self._stamps: deque[int] = deque(maxlen=capacity)
        self._T: deque[F64] = deque(maxlen=capacity)
        self._lock = threading.Condition()
        self._jump_back_ns = int(jump_back_s * 1e9)
        self.out_of_order = 0
        self.time_jumps_back = 0
        self.scans_without_odometry = 0

    def add(self, stamp_ns: int, T_odom_base: F64) -> bool:
        """Append a sample; False (and counted) if it is older than the newest one (a time jump backwards
        restarts the buffer instead: see the class)."""
        with self._lock:
            if self._stamps and stamp_ns < self._stamps[-1] - self._jump_back_ns:
                self.time_jumps_back += 1
                self._stamps.clear()
                self._T.clear()
            if self._stamps and stamp_ns < self._stamps[-1]:
                self.out_of_order += 1
                return False
            if self._stamps and stamp_ns == self._stamps[-1]:
                self._T[-1] = T_odom_base  # the same instant twice (100 Hz sample and scan sample)
                return True
            self._stamps.append(stamp_ns)
            self._T.append(np.asarray(T_odom_base, float))
            self._lock.notify_all()
            return True

    def at(self, stamp_ns: int) -> F64 | None:
        """T_odom_base at stamp_ns: the exact sample, or interpolated between the bracketing samples;
        None if stamp_ns is newer than the newest sample or older than the oldest kept one."""
        with self._lock:
            if not self._stamps or stamp_ns > self._stamps[-1] or stamp_ns < self._stamps[0]:
                return None
            stamps = list(self._stamps)
            i = bisect.bisect_left(stamps, stamp_ns)
            if stamps[i] == stamp_ns:
                return self._T[i].copy()
            T = np.stack([self._T[i - 1], self._T[i]])
        return interpolate_transforms(np.array([stamp_ns]), np.array(stamps[i - 1:i + 1]), T)[0]

    def wait_at(self, stamp_ns: int, timeout_s: float) -> F64 | None:
        """`at(stamp_ns)`, waiting up to timeout_s for odometry to reach stamp_ns (a scan may arrive before the
        odometry sample sent ahead of it: Zenoh keeps order per key, not across keys)."""
        with self._lock:
            self._lock.wait_for(lambda: bool(self._stamps) and self._stamps[-1] >= stamp_ns, timeout_s)
        return self.at(stamp_ns)

    def for_scan(self, stamp_ns: int, timeout_s: float, log: logging.Logger) -> F64 | None:
        """What a node does with each scan: the odometry at its stamp (waiting up to timeout_s), or None —
        counted in `scans_without_odometry` and logged — when there is none (a scan is skipped, never paired
        with a guessed pose)."""
        T = self.wait_at(stamp_ns, timeout_s)
        if T is None:
            self.scans_without_odometry += 1
            log.warning("scan %d: no odometry at its stamp (newest %s); skipped", stamp_ns, self.newest_stamp())
        return T

    def newest_stamp(self) -> int | None:
        with self._lock:
            return self._stamps[-1] if self._stamps else None

    def clear(self) -> None:
        with self._lock:
            self._stamps.clear()
            self._T.clear()


class SeedBuffer(Generic[S]):
    """Seeds by source stamp, the newest `capacity` kept."""

    def __init__(self, capacity: int = 256) -> None:
        self._stamps: list[int] = []
        self._seeds: dict[int, S] = {}
        self._capacity = capacity
        self._lock = threading.Condition()

    def add(self, source_stamp_ns: int, seed: S) -> None:
        with self._lock:
            if source_stamp_ns not in self._seeds:
                bisect.insort(self._stamps, source_stamp_ns)
            self._seeds[source_stamp_ns] = seed
            while len(self._stamps) > self._capacity:
                del self._seeds[self._stamps.pop(0)]
            self._lock.notify_all()

    def exact(self, stamp_ns: int) -> S | None:
        with self._lock:
            return self._seeds.get(stamp_ns)

    def wait_exact(self, stamp_ns: int, timeout_s: float) -> S | None:
        """The seed of exactly this scan, waiting up to timeout_s for it."""
        with self._lock:
            self._lock.wait_for(lambda: stamp_ns in self._seeds, timeout_s)
            return self._seeds.get(stamp_ns)

    def newest_not_after(self, stamp_ns: int) -> S | None:
        with self._lock:
            i = bisect.bisect_right(self._stamps, stamp_ns)
            return self._seeds[self._stamps[i - 1]] if i else None

    def clear(self) -> None:
        with self._lock:
            self._stamps.clear()
            self._seeds.clear()
