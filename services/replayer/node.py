"""Replayer node: publish a Timeline onto the bus in real time (or as fast as the bus takes it)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from tqdm import tqdm

from common import topics
from common.bus import Bus, Publisher, wait_for_subscribers
from common.log import get_logger
from common.messages import Message, ReplayStatus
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

    def _publisher(self, key: str, encoding: str) -> Publisher:
        pub = self._pubs.get((key, encoding))
        if pub is None:
            pub = self.bus.publisher(key, block=True, encoding=encoding or None)
            self._pubs[(key, encoding)] = pub
        return pub

    def publish(self, s: Scheduled) -> None:
        it = s.item
        if it.payload is not None:
            self._publisher(it.key, it.encoding).put_raw(it.payload, it.encoding or None)
            self.last_stamp_ns = max(self.last_stamp_ns, it.t_ns)
        else:
            assert it.build is not None
            msg: Message = it.build(s.shift_ns, s.pass_index)
            self._publisher(it.key, msg.encoding()).publish(msg)
            self.last_stamp_ns = max(self.last_stamp_ns, msg.stamp_ns)
        self.published += 1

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
                self.status("finished")
        finally:
            bar.close()
        return 0
