"""MCAP recording (common.recording, DESIGN §6): write/read round trip of mixed payloads, the file
layout checked independently with the `mcap` library, and recovery of files cut off anywhere."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common import topics
from common.errors import RecordingError
from common.geometry import Pose
from common.messages import (
    MESSAGE_TYPES,
    Message,
    Odometry,
    PointCloud,
    PoseSeed,
    PoseStamped,
    ReplayStatus,
    decode_message,
)
from common.recording import (
    RecordedMessage,
    RecordingWriter,
    read_recording,
    recording_summary,
    recover_recording,
)

T0 = 1_326_030_975_000_000_000


@dataclass(frozen=True)
class Sample:
    key: str
    payload: bytes
    encoding: str
    log_time_ns: int
    stamp_ns: int | None  # None for foreign payloads
    seq: int


def _message(i: int, stamp: int, seq: int) -> tuple[str, Message]:
    """A deterministic mix of types on two robots."""
    robot = "robot0" if i % 5 else "r2"
    kind = i % 4
    if kind == 0:
        n = 50 + i
        pts = (np.arange(n * 3, dtype=np.float32).reshape(n, 3) + i).astype(np.float32)
        return topics.key(topics.LIDAR_POINTS, robot), PointCloud(
            stamp_ns=stamp, seq=seq, points=pts, intensity=np.full(n, i % 256, np.uint8),
            ring=np.arange(n, dtype=np.uint8) % 32)
    if kind == 1:
        cov = None if i % 8 == 1 else np.eye(6) * 0.01
        return topics.key(topics.ODOM, robot), Odometry(
            stamp_ns=stamp, seq=seq, T_odom_base=Pose(np.array([i, 0.0, 0.0]), np.array([0.0, 0, 0, 1])),
            covariance=cov)
    if kind == 2:
        return topics.key(topics.GP_SEED, robot), PoseSeed(
            stamp_ns=stamp, seq=seq, source_stamp_ns=stamp, position=np.array([i, 1.0, 2.0]),
            position_cov=np.eye(3), quaternion=np.array([0.0, 0, 0, 1]), orientation_cov=np.eye(3) * 0.1,
            world_id="w", latency_ms=float(i))
    return topics.key(topics.REPLAY_STATUS, robot), ReplayStatus(
        stamp_ns=stamp, seq=seq, source="nclt", session="2012-02-12", progress=i / 100,
        sensor_stamp_ns=stamp, rate=None if i % 3 else 1.0,
        events=({"type": "kidnap", "from_stamp_ns": 1, "to_stamp_ns": 2},) if i == 7 else ())


def make_samples(n: int) -> list[Sample]:
    """n samples with strictly increasing receive times; stamps differ from receive times; per-key seq;
    two foreign (non-hyloc) payloads among them."""
    out: list[Sample] = []
    seqs: dict[str, int] = {}
    for i in range(n):
        log = T0 + 5_000_000 + i * 1_000_000
        if i in (3, n - 2):
            enc = "" if i == 3 else "text/plain"
            out.append(Sample("hyloc/robot0/notes" if i == 3 else "other/app/log", f"foreign {i}".encode(),
                              enc, log, None, 0))
            continue
        key, _ = _message(i, 0, 0)
        seq = 100 + seqs.get(key, 0)  # per-key counter, from 100 so seq != index
        seqs[key] = seqs.get(key, 0) + 1
        stamp = T0 + i * 1_000_000 + 17
        _, msg = _message(i, stamp, seq)
        out.append(Sample(key, msg.encode(), msg.encoding(), log, stamp, seq))
    return out


def write_samples(path: Path, samples: list[Sample], *, flush_every: int = 0, chunk_size: int = 1 << 20,
                  metadata: dict[str, str] | None = None) -> RecordingWriter:
    w = RecordingWriter(path, chunk_size=chunk_size, metadata=metadata)
    for i, s in enumerate(samples, 1):
        w.write(s.key, s.payload, s.encoding, s.log_time_ns)
        if flush_every and i % flush_every == 0:
            w.flush()
    return w


def assert_matches(got: RecordedMessage, s: Sample) -> None:
    assert (got.key, got.payload, got.encoding, got.log_time_ns) == (s.key, s.payload, s.encoding, s.log_time_ns)
    assert got.publish_time_ns == (s.stamp_ns if s.stamp_ns is not None else s.log_time_ns)
    assert got.sequence == s.seq


# ---------------------------------------------------------------- round trip
def test_write_read_round_trip(tmp_path: Path) -> None:
    samples = make_samples(40)
    path = tmp_path / "sub" / "run.mcap"  # the writer creates the folder
    w = write_samples(path, samples, metadata={"keys": '["hyloc/**"]'})
    assert w.stats.messages == 40 and w.stats.foreign == 2 and w.stats.bad_header == 0
    assert w.stats.bytes == sum(len(s.payload) for s in samples)
    w.close()
    w.close()  # idempotent
    got = list(read_recording(path))
    assert len(got) == len(samples)
    for g, s in zip(got, samples, strict=True):
        assert_matches(g, s)
        if s.stamp_ns is not None:
            assert decode_message(g.payload).stamp_ns == s.stamp_ns
    summ = recording_summary(path)
    per_key: dict[str, int] = {}
    for s in samples:
        per_key[s.key] = per_key.get(s.key, 0) + 1
    assert summ["per_topic"] == per_key == w.stats.per_key
    assert summ["message_count"] == 40
    assert summ["channel_count"] == len(per_key)
    assert summ["schema_count"] == 4  # PointCloud, Odometry, PoseSeed, ReplayStatus
    assert summ["message_start_time"] == samples[0].log_time_ns
    assert summ["message_end_time"] == samples[-1].log_time_ns


def test_read_filters_by_key_and_log_time(tmp_path: Path) -> None:
    samples = make_samples(40)
    path = tmp_path / "run.mcap"
    write_samples(path, samples).close()
    odom = topics.key(topics.ODOM)
    got = list(read_recording(path, keys=[odom]))
    want = [s for s in samples if s.key == odom]
    assert len(got) == len(want) > 3
    for g, s in zip(got, want, strict=True):
        assert_matches(g, s)
    lo, hi = samples[10].log_time_ns, samples[20].log_time_ns
    got = list(read_recording(path, start_ns=lo, end_ns=hi))
    assert [g.log_time_ns for g in got] == [s.log_time_ns for s in samples[10:20]]  # end exclusive
    assert list(read_recording(path, keys=["no/such/key"])) == []


def test_per_key_order_is_kept_with_equal_receive_times(tmp_path: Path) -> None:
    path = tmp_path / "same.mcap"
    w = RecordingWriter(path, chunk_size=4096)
    payloads = []
    for i in range(30):
        m = PoseStamped(stamp_ns=T0 + i, seq=i, T_map_base=Pose.identity())
        payloads.append(m.encode())
        w.write("hyloc/robot0/ground_truth", payloads[-1], m.encoding(), T0)  # one receive time for all
        w.write("hyloc/robot0/other", f"x{i}".encode(), "text/plain", T0)
    w.close()
    got = list(read_recording(path))
    assert [g.payload for g in got if g.key.endswith("ground_truth")] == payloads
    assert [g.sequence for g in got if g.key.endswith("ground_truth")] == list(range(30))
    assert [g.payload for g in got if g.key.endswith("other")] == [f"x{i}".encode() for i in range(30)]


def test_bad_hyloc_header_is_kept_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    w = RecordingWriter(path)
    w.write("hyloc/robot0/odom", b"\xc1 not msgpack", "application/msgpack;Odometry/1", T0 + 5)
    assert w.stats.bad_header == 1 and w.stats.foreign == 0
    w.close()
    (g,) = read_recording(path)
    assert (g.payload, g.publish_time_ns, g.sequence) == (b"\xc1 not msgpack", T0 + 5, 0)
    assert g.encoding == "application/msgpack;Odometry/1"


def test_file_layout_with_the_mcap_library(tmp_path: Path) -> None:
    """Independent check of what DESIGN §6 promises, with mcap.reader directly."""
    samples = make_samples(40)
    path = tmp_path / "run.mcap"
    write_samples(path, samples, metadata={"keys": '["hyloc/**"]', "config": "{}"}).close()
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "hyloc"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        schemas = {s.id: s for s in summary.schemas.values()}
        assert sorted(s.name for s in schemas.values()) == sorted(
            f"hyloc.{n}" for n in ("PointCloud", "Odometry", "PoseSeed", "ReplayStatus"))
        for s in schemas.values():
            assert s.encoding == "jsonschema"
            doc = json.loads(s.data)
            assert doc["title"] == s.name
            assert "stamp_ns" in doc["properties"]
        for ch in summary.channels.values():
            if ch.schema_id:
                name = schemas[ch.schema_id].name.removeprefix("hyloc.")
                assert ch.message_encoding == "msgpack"
                assert ch.metadata["version"] == str(MESSAGE_TYPES[name].VERSION)
                assert ch.metadata["zenoh_encoding"] == MESSAGE_TYPES[name].encoding()
                assert topics.suffix_of(ch.topic) is not None
            else:  # foreign payloads: schemaless, encoding kept
                assert ch.topic in ("hyloc/robot0/notes", "other/app/log")
                assert ch.message_encoding in ("application/octet-stream", "text/plain")
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        assert summary.statistics.message_count == 40
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["hyloc"] == {"keys": '["hyloc/**"]', "config": "{}"}
        msgs = [(ch.topic, m.data, m.log_time, m.publish_time, m.sequence)
                for _s, ch, m in reader.iter_messages(log_time_order=False)]
    assert msgs == [(s.key, s.payload, s.log_time_ns, s.stamp_ns if s.stamp_ns is not None else s.log_time_ns,
                     s.seq) for s in samples]


def test_missing_recording(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"nothing\.mcap: recording not found"):
        list(read_recording(tmp_path / "nothing.mcap"))
    with pytest.raises(RecordingError, match=r"nothing\.mcap: recording not found"):
        recover_recording(tmp_path / "nothing.mcap", tmp_path / "out.mcap")
    (tmp_path / "a-file").write_text("")
    with pytest.raises(RecordingError, match=r"x\.mcap: cannot create recording"):
        RecordingWriter(tmp_path / "a-file" / "x.mcap")


# ---------------------------------------------------------------- unfinished files and recovery
def test_copy_after_flush_recovers_everything_flushed(tmp_path: Path) -> None:
    samples = make_samples(60)
    path = tmp_path / "live.mcap"
    w = RecordingWriter(path, chunk_size=1 << 24)  # chunks end only at flush()
    for s in samples[:25]:
        w.write(s.key, s.payload, s.encoding, s.log_time_ns)
    w.flush()
    shutil.copy(path, tmp_path / "after_flush.mcap")
    for s in samples[25:40]:
        w.write(s.key, s.payload, s.encoding, s.log_time_ns)
    shutil.copy(path, tmp_path / "unflushed.mcap")  # 15 messages only in the open chunk (memory)
    for s in samples[40:]:
        w.write(s.key, s.payload, s.encoding, s.log_time_ns)
    w.close()

    # an unfinished file is refused by the reader, with a hint to recover it
    for name in ("after_flush.mcap", "unflushed.mcap"):
        with pytest.raises(RecordingError, match="recording recover"):
            list(read_recording(tmp_path / name))
        with pytest.raises(RecordingError, match=name):
            recording_summary(tmp_path / name)

    rep = recover_recording(tmp_path / "after_flush.mcap", tmp_path / "fixed.mcap")
    assert (rep.messages, rep.complete) == (25, False) and rep.error
    got = list(read_recording(tmp_path / "fixed.mcap"))
    assert len(got) == 25
    for g, s in zip(got, samples[:25], strict=True):
        assert_matches(g, s)
    assert recording_summary(tmp_path / "fixed.mcap")["message_count"] == 25
    rep = recover_recording(tmp_path / "unflushed.mcap", tmp_path / "fixed2.mcap")
    assert rep.messages == 25  # the open chunk had not reached the file: nothing more, nothing less
    with open(tmp_path / "fixed.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["hyloc.recovered"]["complete"] == "False"


def test_recover_a_finished_file_is_complete_and_identical(tmp_path: Path) -> None:
    samples = make_samples(30)
    write_samples(tmp_path / "a.mcap", samples, flush_every=7).close()
    rep = recover_recording(tmp_path / "a.mcap", tmp_path / "b.mcap")
    assert (rep.messages, rep.complete, rep.error) == (30, True, "")
    assert rep.channels == len({s.key for s in samples})
    for g, s in zip(read_recording(tmp_path / "b.mcap"), samples, strict=True):
        assert_matches(g, s)
    a, b = recording_summary(tmp_path / "a.mcap"), recording_summary(tmp_path / "b.mcap")
    for k in ("message_count", "channel_count", "schema_count", "per_topic", "message_start_time",
              "message_end_time"):
        assert a[k] == b[k], k
    with pytest.raises(RecordingError, match="must differ"):
        recover_recording(tmp_path / "a.mcap", tmp_path / "a.mcap")


def test_recover_truncated_at_many_offsets_gives_exact_prefixes(tmp_path: Path) -> None:
    """Chunks of exactly 6 messages (flush every 6): a file cut at byte b recovers precisely the messages
    of the chunks that end at or before b, byte-identical."""
    per_chunk = 6
    samples = make_samples(48)
    full = tmp_path / "full.mcap"
    write_samples(full, samples, flush_every=per_chunk, chunk_size=1 << 24).close()
    data = full.read_bytes()
    with open(full, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    ends = sorted(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes)
    assert len(ends) == len(samples) // per_chunk
    offsets = sorted({ends[0] - 1, ends[0], ends[0] + 1, ends[3] - 50, ends[3], ends[-1] - 1, ends[-1],
                      ends[-1] + 10, len(data) // 3, len(data) // 2, len(data) - 30, len(data) - 8, len(data) - 1})
    last = -1
    for cut in offsets:
        broken = tmp_path / f"cut{cut}.mcap"
        broken.write_bytes(data[:cut])
        out = tmp_path / f"fixed{cut}.mcap"
        rep = recover_recording(broken, out)
        want = per_chunk * sum(1 for e in ends if e <= cut)
        assert rep.messages == want, (cut, rep)
        assert not rep.complete
        got = list(read_recording(out))
        assert len(got) == want
        for g, s in zip(got, samples, strict=False):
            assert_matches(g, s)
        assert rep.messages >= last
        last = rep.messages
    assert last == len(samples)  # a cut in the summary section loses no message


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all, just text\n", b"\x89MCAP0\r\n"[:4],
                                     b"\x00" * 100])
def test_recover_refuses_non_mcap_or_empty(tmp_path: Path, content: bytes) -> None:
    src = tmp_path / "in.mcap"
    src.write_bytes(content)
    with pytest.raises(RecordingError, match=r"in\.mcap"):
        recover_recording(src, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()  # no half-written output is left behind


def test_recover_just_the_magic_is_empty(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_samples(full, make_samples(5)).close()
    src = tmp_path / "magic.mcap"
    src.write_bytes(full.read_bytes()[:8])
    with pytest.raises(RecordingError, match=r"magic\.mcap"):
        recover_recording(src, tmp_path / "out.mcap")


# ---------------------------------------------------------------- corrupt files must be RecordingError
@pytest.fixture
def finished(tmp_path: Path) -> bytes:
    full = tmp_path / "full.mcap"
    write_samples(full, make_samples(40), flush_every=10).close()
    return full.read_bytes()


@pytest.mark.parametrize("cut", [4, 8, 20, 100, -1])
def test_reader_on_truncated_file_raises_recording_error(tmp_path: Path, finished: bytes, cut: int) -> None:
    """read_recording / recording_summary promise a RecordingError naming the file on a corrupt file
    (McapSource, and so `hyloc replay mcap`, relies on it to exit with a one-line message)."""
    p = tmp_path / "short.mcap"
    p.write_bytes(finished[:cut])
    with pytest.raises(RecordingError, match=r"short\.mcap"):
        list(read_recording(p))
    with pytest.raises(RecordingError, match=r"short\.mcap"):
        recording_summary(p)


def test_reader_on_corrupted_chunk_raises_recording_error(tmp_path: Path, finished: bytes) -> None:
    with open(tmp_path / "full.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    ci = summary.chunk_indexes[0]
    data = bytearray(finished)
    mid = ci.chunk_start_offset + ci.chunk_length // 2  # inside the compressed records
    data[mid:mid + 4] = bytes(b ^ 0xFF for b in data[mid:mid + 4])
    p = tmp_path / "flipped.mcap"
    p.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"flipped\.mcap"):
        list(read_recording(p))
    rep = recover_recording(p, tmp_path / "out.mcap")  # recovery stops at the bad chunk
    assert rep.messages == 0 and not rep.complete
