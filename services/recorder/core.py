"""Recorder core: bus samples in, MCAP records out, with a flush at least every second.

Pure logic over an injected sink (a `common.recording.RecordingWriter` or anything with
`write/flush/close`) and injected sample sources (a `common.bus.Subscription` or anything with
`get/drain/undeclare/dropped`); time and the stop signal come from the caller, so tests drive the
whole loop — drain, drop counts, the final flush, write errors — without a bus or a clock.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from common.bus import Received
from common.errors import RecordingError


class SampleSource(Protocol):
    """What the loop needs of a subscription: its queue and its drop counter."""

    @property
    def dropped(self) -> int: ...
    def get(self, timeout: float | None = None) -> Received | None: ...
    def drain(self) -> list[Received]: ...
    def undeclare(self) -> None: ...


class Sink(Protocol):
    def write(self, key: str, payload: bytes, encoding: str, log_time_ns: int) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


@dataclass
class RecorderCounts:
    recorded: int = 0
    bytes: int = 0
    flushes: int = 0
    failed: int = 0
    dropped: int = 0  # samples the subscriptions' queues could not take (their counters, summed)


class RecorderCore:
    """Writes every received sample; flushes when `flush_interval_ns` has passed since the last flush."""

    def __init__(self, sink: Sink, flush_interval_ns: int = 500_000_000) -> None:
        if flush_interval_ns <= 0:
            raise ValueError("flush_interval_ns must be positive")
        self.sink = sink
        self.flush_interval_ns = flush_interval_ns
        self.counts = RecorderCounts()
        self._last_flush_ns: int | None = None

    def on_sample(self, rec: Received) -> None:
        self.sink.write(rec.key, rec.payload, rec.encoding, rec.recv_ns)
        self.counts.recorded += 1
        self.counts.bytes += len(rec.payload)

    def tick(self, now_ns: int) -> bool:
        """Flush if due. Returns True when it flushed."""
        if self._last_flush_ns is None:
            self._last_flush_ns = now_ns
            return False
        if now_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.sink.flush()
            self.counts.flushes += 1
            self._last_flush_ns = now_ns
            return True
        return False

    def finish(self) -> None:
        self.sink.close()

    def run(self, sources: Sequence[SampleSource], *, stop: Callable[[], bool], clock_ns: Callable[[], int],
            deadline_ns: int | None = None, poll_s: float = 0.05, batch: int = 256) -> RecorderCounts:
        """Record from `sources` until `stop()` or `clock_ns()` reaches `deadline_ns`; then unsubscribe,
        write what is still queued, flush, and count the drops. The sink stays open (`finish` closes it,
        after the caller has added its metadata).

        A sample is waited for up to `poll_s` (split over the sources) when none came in the last round,
        and at most `batch` are taken from one source in a row, so flushes stay timely under load. A
        failing write or flush ends the loop and raises RecordingError (after the final flush is tried):
        a recorder that cannot write must not go on looking as if it recorded.
        """
        error: Exception | None = None
        idle = True
        try:
            while not stop() and (deadline_ns is None or clock_ns() < deadline_ns):
                wait = poll_s / len(sources) if idle and sources else 0.0
                idle = True
                for src in sources:
                    for _ in range(batch):
                        rec = src.get(timeout=wait)
                        wait = 0.0
                        if rec is None:
                            break
                        self.on_sample(rec)
                        idle = False
                self.tick(clock_ns())
        except Exception as e:  # reported below, with the count so far
            error = e
        finally:
            # unsubscribe first so nothing arrives after the drain, then write what is queued
            for src in sources:
                src.undeclare()
            try:
                if error is None:
                    for src in sources:
                        for rec in src.drain():
                            self.on_sample(rec)
                self.sink.flush()
                self.counts.flushes += 1
            except Exception as e:  # a flush that fails is reported like a write that fails
                error = error or e
            self.counts.dropped = sum(src.dropped for src in sources)
        if error is not None:
            self.counts.failed += 1
            raise RecordingError(f"recorder: writing failed after {self.counts.recorded} messages: "
                                 f"{type(error).__name__}: {error}") from error
        return self.counts
