"""Recorder core: bus samples in, MCAP records out, with a flush at least every second.

Pure logic over an injected sink (a `common.recording.RecordingWriter` or anything with
`write/flush/close`); time comes from the caller, so tests drive it without a bus or a clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from common.bus import Received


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
