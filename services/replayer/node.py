"""Replayer node: publish a Timeline onto the bus in real time (or as fast as the bus takes it)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from tqdm import tqdm

from common import topics
from common.bus import Bus, Publisher, wait_for_subscribers
from common.errors import DecodeError, HylocError
from common.log import get_logger
from common.messages import Message, PoseEstimate, ReplayStatus, peek_header
from services.replayer.core import Scheduled, Timeline, sleep_needed_s

log = get_logger("replay")


class ReplayNode:
    """Owns one publisher per key (congestion control BLOCK: replay must not drop) and the
    periodic `replay/status`."""

    def __init__(self, bus: Bus, *, source: str, session: str, total: int | None, rate: float | None,
                 publish_status: bool = True, status_period_s: float = 1.0) -> None:
        self.bus = bus
        self.source, self.session, self.total, self.rate = source, session, total, rate
        self.publish_status = publish_status
        self.status_period_s = status_period_s
        self._pubs: dict[tuple[str, str], Publisher] = {}
        self._status_pub = bus.publisher(bus.key(topics.REPLAY_STATUS)) if publish_status else None
        self.published = 0
        self.last_stamp_ns = 0
        self.events: list[dict[str, Any]] = []
        self.lockstep_timeouts = 0
        self._pending_scan_ns: int | None = None  # lockstep: the scan whose pose is awaited
        self.skipped: list[str] = []  # messages that could not be built (bad input), with the reason
        self._poses: Any = None

    def enable_lockstep(self, timeout_s: float) -> None:
        """Publish the next scan only once the `mcl/pose` of the previous one has arrived (DESIGN §6)."""
        self._lockstep_timeout_s = timeout_s
        self._poses = self.bus.subscribe(self.bus.key(topics.MCL_POSE), capacity=4096)

    def _await_pose(self, scan_stamp_ns: int) -> None:
        deadline = time.monotonic() + self._lockstep_timeout_s
        while not self.bus.stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                self.lockstep_timeouts += 1
                log.warning("lockstep: no mcl/pose for scan %d within %.1f s; going on",
                            scan_stamp_ns, self._lockstep_timeout_s)
                return
            rec = self._poses.get(timeout=min(left, 0.1))
            if rec is None:
                continue
            try:
                pose = PoseEstimate.decode(rec.payload)
            except DecodeError as e:
                self.bus.stats.count_bad()
                log.warning("lockstep: bad mcl/pose payload: %s", e)
                continue
            if pose.source_stamp_ns >= scan_stamp_ns:
                return

    def _publisher(self, key: str, encoding: str) -> Publisher:
        pub = self._pubs.get((key, encoding))
        if pub is None:
            pub = self.bus.publisher(key, block=True, encoding=encoding or None)
            self._pubs[(key, encoding)] = pub
        return pub

    def publish(self, s: Scheduled) -> None:
        """Publish one item; an item whose data is bad (HylocError) is logged, counted and skipped.

        Under lockstep, a scan goes out only once the mcl/pose of the previous scan has arrived; what
        lies between two scans (odometry, ground truth) goes out at once, so the filter never waits for
        the odometry of a scan the replayer is holding back.
        """
        it = s.item
        lockstep = self._poses is not None and it.is_scan
        if it.payload is not None:
            stamp = it.t_ns
            if lockstep:
                try:
                    stamp = peek_header(it.payload)["stamp_ns"]
                except DecodeError:
                    self.bus.stats.count_bad()
                self._await_previous_pose()
            self._publisher(it.key, it.encoding).put_raw(it.payload, it.encoding or None)
        else:
            assert it.build is not None
            try:
                msg: Message = it.build(s.shift_ns, s.pass_index)
            except HylocError as e:  # e.g. a corrupt .bin: skip it, count it, keep replaying
                self.bus.stats.count_bad()
                self.skipped.append(str(e))
                log.warning("skipped: %s", e)
                return
            if lockstep:
                self._await_previous_pose()
            self._publisher(it.key, msg.encoding()).publish(msg)
            stamp = msg.stamp_ns
        self.last_stamp_ns = max(self.last_stamp_ns, stamp)
        self.published += 1
        if lockstep:
            self._pending_scan_ns = stamp

    def _await_previous_pose(self) -> None:
        if self._pending_scan_ns is not None:
            self._await_pose(self._pending_scan_ns)
            self._pending_scan_ns = None

    def status(self, state: str) -> None:
        if self._status_pub is None:
            return
        progress = min(1.0, self.published / self.total) if self.total else (1.0 if state == "finished" else 0.0)
        self._status_pub.publish(ReplayStatus(
            stamp_ns=self.last_stamp_ns, source=self.source, session=self.session, progress=progress,
            sensor_stamp_ns=self.last_stamp_ns, rate=self.rate, state=state,
            messages_published=self.published, events=tuple(self.events)))

    def run(self, timeline: Timeline, *, wait_key: str | None, wait_s: float,
            on_published: Callable[[Scheduled], None] | None = None, progress: bool = True) -> int:
        if wait_key and wait_s > 0 and not wait_for_subscribers(self.bus, wait_key, wait_s):
            log.warning("no subscriber on %s after %.1f s; replaying anyway", wait_key, wait_s)
        bar = tqdm(total=self.total, unit="msg", desc=f"replay {self.session}", disable=not progress,
                   mininterval=0.5)
        t_start = time.monotonic_ns()
        next_status = 0.0
        try:
            for s in timeline:
                if self.bus.stop.is_set():
                    break
                delay = sleep_needed_s(s.due_ns, time.monotonic_ns() - t_start)
                if delay > 0 and self.bus.wait(delay):
                    break
                self.publish(s)
                bar.update(1)
                if on_published is not None:
                    on_published(s)
                now = time.monotonic()
                if now >= next_status:
                    self.status("playing")
                    next_status = now + self.status_period_s
            else:
                self._await_previous_pose()  # the last scan's pose, so its consumers see the whole run
                self.status("finished")
        finally:
            bar.close()
        return 0


def summary_line(node: ReplayNode) -> str:
    t = node.bus.stats.totals()
    extra = f", lockstep timeouts {node.lockstep_timeouts}" if node.lockstep_timeouts else ""
    return (f"replayer: done: messages in {t['in']}, out {node.published}, dropped 0, bad {t['bad']}"
            f"{extra}")
