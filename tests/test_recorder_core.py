"""The recorder core (services/recorder/core.py): every sample reaches the sink as received, and the
sink is flushed on the configured cadence, driven by injected times (no bus, no clock)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from common.bus import Received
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
