"""MCAP source of the replayer: recorded messages, byte-identical, paced by their log time."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import breakup_chunk

from common import topics
from common.errors import RecordingError
from common.recording import read_recording, recording_summary
from common.topics import key_matches
from services.replayer.core import ReplayItem, ReplayTimingConfig


def verify_chunks(path: str | Path) -> int:
    """Read every chunk the summary indexes, check its CRC and parse its records; the number of chunks.

    RecordingError naming the file and the damaged chunk's byte offset. One full read of the file: what
    `replay mcap --verify` pays so that a damaged chunk fails before anything is published."""
    p = Path(path)
    recording_summary(p)  # RecordingError on an empty, unfinished or unreadable file
    with open(p, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None  # recording_summary refused a file without one
        indexes = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
        for n, ci in enumerate(indexes, 1):
            where = f"{p}: chunk {n} of {len(indexes)} at byte offset {ci.chunk_start_offset}"
            try:
                f.seek(ci.chunk_start_offset)
                head = ReadDataStream(f)
                opcode, length = head.read1(), head.read8()
                if opcode != Opcode.CHUNK or length != ci.chunk_length - 9:
                    raise RecordingError(f"{where}: expected a chunk record of {ci.chunk_length - 9} bytes as the "
                                         f"summary indexes, found opcode {opcode:#04x} of {length} bytes")
                breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
            except RecordingError:
                raise
            except Exception as e:  # CRC mismatch, zstd/lz4 or struct errors: the mcap library raises many types
                raise RecordingError(f"{where}: damaged ({type(e).__name__}: {e}); `hyloc recording recover` "
                                     "salvages the other chunks") from e
    return len(indexes)


class McapSource:
    """Re-opens the recording on every pass (replay --loop); reads lazily, in log-time order.

    `verify`: check every chunk first (verify_chunks), so a damaged one fails here, before the bus opens,
    not after the chunks before it went out."""

    def __init__(self, path: str | Path, *, verify: bool = False) -> None:
        self.path = Path(path)
        self.summary = recording_summary(self.path)  # RecordingError on unfinished/corrupt files
        if verify:
            verify_chunks(self.path)
        self.total = int(self.summary["message_count"])
        self.keys = sorted(self.summary["per_topic"])
        self.kind = "mcap"
        self.label = str(self.path)
        # a recording that holds its own replay/status replays it; a second one would contradict it
        self.publishes_status = not any(k.endswith("/" + topics.REPLAY_STATUS) for k in self.keys)

    def replayed_keys(self, cfg: ReplayTimingConfig) -> list[str]:
        return [k for k in self.keys if cfg.topics is None or any(key_matches(e, k) for e in cfg.topics)]

    def count_in_window(self, cfg: ReplayTimingConfig) -> int:
        """Messages on the replayed keys (the --start/--end window is not applied: an upper bound)."""
        return sum(int(self.summary["per_topic"][k]) for k in self.replayed_keys(cfg))

    def wait_key(self, cfg: ReplayTimingConfig) -> str | None:
        """A key the replay will actually publish (a subscriber of it means someone listens)."""
        keys = self.replayed_keys(cfg)
        return keys[0] if keys else None

    def describe(self) -> str:
        return f"{self.path} ({self.total} messages, {len(self.keys)} keys)"

    def __call__(self) -> Iterator[ReplayItem]:
        for m in read_recording(self.path):
            yield ReplayItem(t_ns=m.log_time_ns, key=m.key, payload=m.payload, encoding=m.encoding,
                             is_scan=m.key.endswith("/" + topics.LIDAR_POINTS))
