"""Replayer node: publish a Timeline onto the bus in real time (or as fast as the bus takes it)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from common import topics
from common.bus import Bus, BusConfig, Publisher, TypedSubscription, wait_for_subscribers
from common.errors import DecodeError, HylocError
from common.log import get_logger
from common.messages import Message, PoseEstimate, ReplayStatus, peek_header
from common.progress import progress_bar
from services.replayer.config import ReplayConfig
from services.replayer.core import ReplayItem, ReplayTimingConfig, Scheduled, Timeline, sleep_needed_s

log = get_logger("replay")
DRAIN_TIMEOUT_S = 30.0  # the longest the replayer waits at exit for its consumers to take what it sent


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
        # BLOCK like the data: a DROP status was lost on the way to the recorder under load (issue 11, test_load)
        self._status_pub = bus.publisher(bus.key(topics.REPLAY_STATUS), block=True) if publish_status else None
        self.published = 0
        self.last_stamp_ns = 0
        self.events: list[dict[str, Any]] = []
        self.lockstep_timeouts = 0
        self._pending_scan_ns: int | None = None  # lockstep: the scan whose pose is awaited
        self.skipped: list[str] = []  # messages that could not be built (bad input), with the reason
        self._poses: TypedSubscription[PoseEstimate] | None = None
        self.finished = False  # the timeline ran to its end (not stopped by a signal)

    def enable_lockstep(self, timeout_s: float) -> None:
        """Publish the next scan only once the `mcl/pose` of the previous one has arrived (DESIGN §6)."""
        self._lockstep_timeout_s = timeout_s
        self._poses = self.bus.subscribe_typed(self.bus.key(topics.MCL_POSE), PoseEstimate, capacity=4096)

    def _await_pose(self, scan_stamp_ns: int) -> None:
        assert self._poses is not None
        deadline = time.monotonic() + self._lockstep_timeout_s
        while not self.bus.stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                self.lockstep_timeouts += 1
                log.warning("lockstep: no mcl/pose for scan %d within %.1f s; going on",
                            scan_stamp_ns, self._lockstep_timeout_s)
                return
            got = self._poses.get(timeout=min(left, 0.1))  # a bad mcl/pose is counted and logged there
            if got is not None and got[0].source_stamp_ns >= scan_stamp_ns:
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
        bar = progress_bar(total=self.total, unit="msg", desc=f"replay {self.session}", disable=not progress,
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
                self.finished = True
        finally:
            bar.close()
            self.drain()
        return 0

    def drain(self, timeout_s: float = DRAIN_TIMEOUT_S) -> bool:
        """Before the session closes, a round trip to every live service's @info queryable: Zenoh keeps order per
        link, so a service's reply comes after it took every message put before the query. Without it, what
        still sat in this process's transmit queue was lost at close (issue 11: ~20 scans at --rate max, the
        last of the run). Queries are repeated (one may be dropped under load) until every service that has a
        liveliness token answered or `timeout_s` passed; False (logged) then."""
        deadline = time.monotonic() + timeout_s
        alive = set(self.bus.alive_services(timeout=min(1.0, timeout_s)))
        answered: set[tuple[str, str]] = set()
        while not alive <= answered:
            left = deadline - time.monotonic()
            if left <= 0:
                log.warning("at exit: no answer from %s within %.0f s; what they had not taken yet is lost",
                            sorted(f"{r}/{s}" for r, s in alive - answered), timeout_s)
                return False
            answered |= {(str(i.get("robot")), str(i.get("service"))) for i in
                         self.bus.service_infos(timeout=min(2.0, left))}
        return True


def summary_line(node: ReplayNode) -> str:
    """The exit summary, every counter real: messages in, out (the replayed ones), dropped (samples our
    own subscriptions' queues could not take), bad (undecodable mcl/pose or scan headers), items skipped
    as corrupt, replay/status messages sent, lockstep timeouts, and whether it stopped early."""
    t = node.bus.stats.totals()
    line = (f"replayer: done: messages in {t['in']}, out {node.published}, dropped {t['dropped']}, "
            f"bad {t['bad']}; skipped {len(node.skipped)} corrupt, replay/status {t['out'] - node.published}")
    if node._poses is not None:
        line += f", lockstep timeouts {node.lockstep_timeouts}"
    kidnaps = sum(e.get("type") == "kidnap" for e in node.events)
    if kidnaps:
        line += f", kidnaps {kidnaps}"
    if node.total is not None and not node.finished:
        line += f"; stopped early after {node.published} of {node.total}"
    return line


class ReplaySource(Protocol):
    """What the runner needs of a source (NcltSource, McapSource): its items and how to describe them."""

    kind: str  # "nclt" or "mcap", as in replay/status
    label: str  # the session date or the recording's path
    publishes_status: bool  # False when the source replays a recorded replay/status itself

    def __call__(self) -> Iterable[ReplayItem]: ...
    def count_in_window(self, cfg: ReplayTimingConfig) -> int: ...
    def wait_key(self, cfg: ReplayTimingConfig) -> str | None: ...
    def describe(self) -> str: ...


def run_replay(cfg: ReplayConfig, bus_cfg: BusConfig, source: ReplaySource) -> int:
    """The one runner of both sources: Timeline(source) through a ReplayNode, loop passes announced as
    replay/status events, the summary line at the end (also when stopped by a signal)."""
    total = source.count_in_window(cfg)
    with Bus("replayer", bus_cfg) as bus:
        node = ReplayNode(bus, source=source.kind, session=source.label, total=total, rate=cfg.rate,
                          publish_status=source.publishes_status)
        if cfg.lockstep:
            node.enable_lockstep(cfg.lockstep_timeout_s)
        pace = "in lockstep" if cfg.lockstep else f"at rate {cfg.rate or 'max'}"
        print(f"replayer: {source.describe()}; {total} messages {pace} ({bus.endpoints()})", flush=True)
        last_pass = [0]
        announced: set[tuple[int, int]] = set()  # (pass, stamp) of the item events already in replay/status

        def on_published(s: Scheduled) -> None:
            if s.pass_index != last_pass[0]:
                last_pass[0] = s.pass_index
                node.events.append({"type": "loop", "pass": s.pass_index, "stamp_ns": s.item.t_ns + s.shift_ns})
            ev = s.item.event
            if ev is not None and (s.pass_index, ev["stamp_ns"]) not in announced:
                # a kidnap: in replay/status at once (evaluation pairs it with the scan by stamp_ns)
                announced.add((s.pass_index, ev["stamp_ns"]))
                node.events.append({**ev, "stamp_ns": ev["stamp_ns"] + s.shift_ns, "pass": s.pass_index})
                node.status("playing")

        try:
            return node.run(Timeline(source, cfg), wait_key=source.wait_key(cfg), wait_s=cfg.wait_subscribers_s,
                            on_published=on_published, progress=cfg.progress)
        finally:
            print(summary_line(node), flush=True)
