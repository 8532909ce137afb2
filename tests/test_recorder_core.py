"""The recorder core (services/recorder/core.py): every sample reaches the sink as received, and the
sink is flushed on the configured cadence, driven by injected times (no bus, no clock)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from common.bus import Received
from common.errors import RecordingError
from common.recording import RecordingWriter, read_recording
from services.recorder.config import RecorderConfig
from services.recorder.core import RecorderCore

MS = 1_000_000


class FakeSink:
    def __init__(self) -> None:
        self.calls: list[tuple[object, ...]] = []

    def write(self, key: str, payload: bytes, encoding: str, log_time_ns: int) -> None:
        self.calls.append(("write", key, payload, encoding, log_time_ns))

    def flush(self) -> None:
        self.calls.append(("flush",))

    def close(self) -> None:
        self.calls.append(("close",))

    def count(self, what: str) -> int:
        return sum(1 for c in self.calls if c[0] == what)


def test_samples_are_written_as_received() -> None:
    sink = FakeSink()
    core = RecorderCore(sink)
    recs = [Received("hyloc/robot0/odom", b"abc", "application/msgpack;Odometry/1", 10),
            Received("other/key", b"", "", 11), Received("hyloc/r2/lidar/points", b"x" * 1000, "zz", 12)]
    for r in recs:
        core.on_sample(r)
    assert sink.calls == [("write", r.key, r.payload, r.encoding, r.recv_ns) for r in recs]
    assert (core.counts.recorded, core.counts.bytes, core.counts.flushes) == (3, 1003, 0)
    core.finish()
    assert sink.calls[-1] == ("close",)


def test_flush_cadence_regular_ticks() -> None:
    sink = FakeSink()
    core = RecorderCore(sink, flush_interval_ns=500 * MS)
    flushed_at = []
    for i in range(31):  # a tick every 100 ms for 3 s
        now = 1_000_000_000_000 + i * 100 * MS
        core.on_sample(Received("k", b"p", "", now))
        if core.tick(now):
            flushed_at.append(i * 100)
    assert flushed_at == [500, 1000, 1500, 2000, 2500, 3000]
    assert core.counts.flushes == sink.count("flush") == 6
    assert sink.count("write") == 31
    # each flush follows the writes before it: the sink sees write..., flush, write..., flush
    first_flush = sink.calls.index(("flush",))
    assert sink.calls[first_flush - 1][0] == "write" and first_flush == 6


def test_first_tick_starts_the_clock() -> None:
    sink = FakeSink()
    core = RecorderCore(sink, flush_interval_ns=500 * MS)
    assert core.tick(10**12) is False  # the first tick only starts the clock
    assert core.tick(10**12 + 499 * MS) is False
    assert core.tick(10**12 + 500 * MS) is True
    assert core.tick(10**12 + 500 * MS) is False
    assert core.tick(10**12 + 2_000 * MS) is True  # a late tick flushes once, not three times
    assert sink.count("flush") == 2


def test_flush_gap_is_bounded_with_irregular_ticks() -> None:
    """With ticks at most `p` apart, consecutive flushes are at most interval + p apart: the default
    interval and the recorder's 50 ms poll keep DESIGN's 'at least every second'."""
    rng = np.random.default_rng(0)
    interval = int(RecorderConfig().flush_interval_s * 1e9)
    poll = 300 * MS
    times = np.cumsum(rng.integers(1, poll, 2000)) + 5 * 10**12
    sink = FakeSink()
    core = RecorderCore(sink, flush_interval_ns=interval)
    flushes = [int(t) for t in times if core.tick(int(t))]
    assert len(flushes) > 10
    gaps = np.diff([int(times[0]), *flushes])
    assert gaps.max() <= interval + poll <= 1_000 * MS
    assert gaps.min() >= interval


@pytest.mark.parametrize("bad", [0, -1])
def test_interval_must_be_positive(bad: int) -> None:
    with pytest.raises(ValueError, match="positive"):
        RecorderCore(FakeSink(), flush_interval_ns=bad)


def test_core_with_the_real_writer_flushes_chunks(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    w = RecordingWriter(path, chunk_size=1 << 24)
    core = RecorderCore(w, flush_interval_ns=100 * MS)
    sizes = []
    for i, t in enumerate(itertools.count(10**12, 60 * MS)):
        if i == 20:
            break
        core.on_sample(Received("foo/bar", b"payload %d" % i, "text/plain", t))
        if core.tick(t):
            sizes.append(path.stat().st_size)
    assert len(sizes) == core.counts.flushes >= 5
    assert all(b > a for a, b in itertools.pairwise(sizes))  # each flush puts a chunk on disk
    core.finish()
    assert [m.payload for m in read_recording(path)] == [b"payload %d" % i for i in range(20)]


class Clock:
    """Fake wall clock: every reading advances it by `step_ns`."""

    def __init__(self, step_ns: int = 100 * MS) -> None:
        self.now, self.step = 0, step_ns

    def __call__(self) -> int:
        self.now += self.step
        return self.now


class FakeSource:
    """A subscription's queue without Zenoh: batch k arrives at clock time `at[k]`; drops counted as
    Zenoh's callback would; `left_queued` is what sits in the queue when the loop stops."""

    def __init__(self, clock: Clock, batches: list[tuple[int, list[Received]]], dropped: int = 0,
                 left_queued: list[Received] | None = None) -> None:
        self.clock, self.batches = clock, batches
        self.queue: list[Received] = []
        self.dropped = dropped
        self.left_queued = left_queued or []
        self.undeclared = False

    def get(self, timeout: float | None = None) -> Received | None:
        while self.batches and self.batches[0][0] <= self.clock.now:
            self.queue.extend(self.batches.pop(0)[1])
        return self.queue.pop(0) if self.queue else None

    def drain(self) -> list[Received]:
        assert self.undeclared, "drained before unsubscribing: samples could arrive after the drain"
        out, self.queue = self.queue + self.left_queued, []
        return out

    def undeclare(self) -> None:
        self.undeclared = True


def recs(key: str, n: int, t0: int) -> list[Received]:
    return [Received(key, b"%s-%d" % (key.encode(), i), "", t0 + i) for i in range(n)]


def test_run_drains_in_order_counts_drops_and_flushes_at_the_end() -> None:
    sink = FakeSink()
    core = RecorderCore(sink, flush_interval_ns=500 * MS)
    clock = Clock()
    a = FakeSource(clock, [(0, recs("a", 3, 0)), (300 * MS, recs("a2", 2, 10))], dropped=4,
                   left_queued=recs("a3", 2, 20))
    b = FakeSource(clock, [(200 * MS, recs("b", 300, 100))], dropped=1)  # more than one round's batch
    counts = core.run([a, b], stop=lambda: clock.now > 1_000 * MS, clock_ns=clock)
    written = [p for c in sink.calls if c[0] == "write" for p in [c[2]] if isinstance(p, bytes)]
    want_a = [r.payload for r in recs("a", 3, 0) + recs("a2", 2, 10) + recs("a3", 2, 20)]
    want_b = [r.payload for r in recs("b", 300, 100)]
    assert [p for p in written if p.startswith(b"a")] == want_a  # each key in its order, nothing lost
    assert [p for p in written if p.startswith(b"b")] == want_b
    assert counts.recorded == len(want_a) + len(want_b) and counts.dropped == 5
    assert a.undeclared and b.undeclared
    assert sink.count("flush") >= 2  # on the cadence while running...
    assert sink.calls[-1] == ("flush",)  # ...and once more after the drain; closing is finish()'s job
    assert sink.count("close") == 0
    core.finish()
    assert sink.calls[-1] == ("close",)


def test_run_stops_at_the_deadline() -> None:
    sink = FakeSink()
    core = RecorderCore(sink)
    clock = Clock()
    src = FakeSource(clock, [(i * 100 * MS, recs("k", 1, i)) for i in range(100)])
    core.run([src], stop=lambda: False, clock_ns=clock, deadline_ns=1_000 * MS)
    assert 3 <= core.counts.recorded <= 10  # stopped by the clock, not by running out of samples
    assert src.undeclared and sink.calls[-1] == ("flush",)


def test_a_write_error_is_reported_not_swallowed() -> None:
    class FailingSink(FakeSink):
        def write(self, key: str, payload: bytes, encoding: str, log_time_ns: int) -> None:
            if len(self.calls) == 2:
                raise OSError(28, "No space left on device")
            super().write(key, payload, encoding, log_time_ns)

    sink = FailingSink()
    core = RecorderCore(sink)
    clock = Clock()
    src = FakeSource(clock, [(0, recs("k", 5, 0))], left_queued=recs("late", 3, 10))
    with pytest.raises(RecordingError, match=r"after 2 messages: OSError: .*No space left"):
        core.run([src], stop=lambda: False, clock_ns=clock)
    assert core.counts.recorded == 2 and core.counts.failed == 1
    assert src.undeclared and sink.calls[-1] == ("flush",)  # what was written is still flushed
