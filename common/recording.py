"""MCAP recording (DESIGN §6): a writer that records bus samples as received, a reader, and
recovery of a file whose writer was killed.

Layout: MCAP topic == Zenoh key; channel message_encoding "msgpack" for hyloc messages (the Zenoh
encoding `application/msgpack;<Schema>/<version>`), with one schema record per message type
(name `hyloc.<Schema>`, a JSON Schema of the decoded fields) and the version in the channel
metadata. Payloads of other encodings are kept too, on schemaless channels whose metadata carries
the Zenoh encoding. `log_time` = receive time, `publish_time` = the message's header stamp (the
receive time for foreign payloads); zstd chunks; `flush()` closes the open chunk so a killed
recorder loses at most what came since the last flush.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from common.errors import DecodeError, RecordingError
from common.messages import MESSAGE_TYPES, json_schema, parse_encoding, peek_header

PROFILE = "hyloc"
MESSAGE_ENCODING = "msgpack"
DEFAULT_CHUNK_SIZE = 4 * 2**20


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording: key (== topic), the payload bytes as received, the Zenoh encoding,
    log_time_ns (receive), publish_time_ns (header stamp), sequence (header seq or 0)."""

    key: str
    payload: bytes
    encoding: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int


@dataclass
class WriterStats:
    messages: int = 0
    bytes: int = 0
    foreign: int = 0  # payloads that are not hyloc messages (kept, schemaless)
    bad_header: int = 0  # hyloc encoding but an unreadable header (kept, counted)
    per_key: dict[str, int] = field(default_factory=dict)


class RecordingWriter:
    """Append bus samples to an MCAP file without decoding their bodies.

    `write()` registers a channel per key on first sight. Call `flush()` at least once a second
    and `close()` at the end (it writes the summary with statistics and indexes).
    """

    def __init__(self, path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot create recording ({e.strerror})") from e
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="hyloc")
        if metadata:
            self._writer.add_metadata("hyloc", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[tuple[str, int], int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.stats = WriterStats()
        self._closed = False

    def _schema_id(self, schema: str, version: int) -> int:
        sid = self._schemas.get((schema, version))
        if sid is None:
            cls = MESSAGE_TYPES.get(schema)
            doc = json_schema(cls) if cls is not None and version == cls.VERSION else \
                {"title": f"hyloc.{schema}", "description": f"unknown to this recorder (version {version})"}
            sid = self._writer.register_schema(f"hyloc.{schema}", "jsonschema", json.dumps(doc).encode())
            self._schemas[(schema, version)] = sid
        return sid

    def _channel_id(self, key: str, encoding: str) -> int:
        cid = self._channels.get((key, encoding))
        if cid is None:
            parsed = parse_encoding(encoding)
            if parsed is not None:
                schema, version = parsed
                cid = self._writer.register_channel(
                    key, MESSAGE_ENCODING, self._schema_id(schema, version),
                    {"version": str(version), "zenoh_encoding": encoding})
            else:
                cid = self._writer.register_channel(key, encoding or "application/octet-stream", 0,
                                                    {"zenoh_encoding": encoding})
            self._channels[(key, encoding)] = cid
        return cid

    def write(self, key: str, payload: bytes, encoding: str, log_time_ns: int) -> None:
        """Record one sample. Never decodes the body: only the header for publish_time and seq."""
        publish, seq = log_time_ns, 0
        if parse_encoding(encoding) is not None:
            try:
                head = peek_header(payload)
                publish, seq = head["stamp_ns"], head["seq"] & 0xFFFFFFFF
            except DecodeError:
                self.stats.bad_header += 1
        else:
            self.stats.foreign += 1
        cid = self._channel_id(key, encoding)
        self._writer.add_message(cid, log_time=log_time_ns, data=payload, publish_time=publish, sequence=seq)
        self.stats.messages += 1
        self.stats.bytes += len(payload)
        self.stats.per_key[key] = self.stats.per_key.get(key, 0) + 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (survives a SIGKILL of this process)."""
        self._writer.flush()

    def fsync(self) -> None:
        self.flush()
        os.fsync(self._stream.fileno())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._stream.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _to_recorded(channel: Channel, message: Message) -> RecordedMessage:
    return RecordedMessage(channel.topic, message.data, channel.metadata.get("zenoh_encoding", ""),
                           message.log_time, message.publish_time, message.sequence)


def read_recording(path: str | Path, *, keys: Iterable[str] | None = None, start_ns: int | None = None,
                   end_ns: int | None = None) -> Iterator[RecordedMessage]:
    """Messages of a finished recording in log-time order; `keys` filters by exact topic,
    start/end by log time (end exclusive). RecordingError naming the file on a corrupt file."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: recording not found")
    if p.stat().st_size == 0:
        raise RecordingError(f"{p}: empty file (0 bytes), expected an MCAP recording")
    with open(p, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            it = reader.iter_messages(topics=list(keys) if keys is not None else None,
                                      starting_at=start_ns, ending_before=end_ns, log_time_order=True)
            for _schema, channel, message in it:
                yield _to_recorded(channel, message)
        except Exception as e:  # the mcap library raises many types (McapError, zstd, struct, OSError)
            if isinstance(e, RecordingError):
                raise
            raise RecordingError(f"{p}: not a readable MCAP recording ({type(e).__name__}: {e}); "
                                 f"if its writer was killed, try `hyloc recording recover`") from e


def recording_summary(path: str | Path) -> dict[str, Any]:
    """Statistics from the summary section: message count, per-topic counts, time span."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: recording not found")
    if p.stat().st_size == 0:
        raise RecordingError(f"{p}: empty file (0 bytes), expected an MCAP recording")
    with open(p, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception as e:  # as in read_recording: the mcap library raises many types on damaged bytes
            raise RecordingError(f"{p}: cannot read MCAP summary ({type(e).__name__}: {e}); if its writer was "
                                 "killed, try `hyloc recording recover`") from e
    if summary is None or summary.statistics is None:
        raise RecordingError(f"{p}: MCAP has no summary statistics (unfinished? try `hyloc recording recover`)")
    st = summary.statistics
    counts: dict[str, int] = {}
    for cid, n in st.channel_message_counts.items():
        topic = summary.channels[cid].topic
        counts[topic] = counts.get(topic, 0) + n
    return {"message_count": st.message_count, "channel_count": st.channel_count,
            "schema_count": st.schema_count, "chunk_count": st.chunk_count,
            "message_start_time": st.message_start_time, "message_end_time": st.message_end_time,
            "per_topic": counts}


@dataclass
class RecoverReport:
    messages: int
    channels: int
    complete: bool  # the input had its footer: nothing was lost
    error: str  # why reading stopped, when it did


def recover_recording(broken: str | Path, fixed: str | Path) -> RecoverReport:
    """Copy every complete record of `broken` (e.g. a recorder killed mid-chunk) into a finished,
    indexed MCAP at `fixed`. Messages keep their order, bytes, times and channels."""
    src, dst = Path(broken), Path(fixed)
    if not src.is_file():
        raise RecordingError(f"{src}: recording not found")
    if src.resolve() == dst.resolve():
        raise RecordingError(f"{dst}: the output must differ from the input")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    n, complete, error = 0, False, ""
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.ZSTD)
        try:
            reader = StreamReader(f, validate_crcs=True)
            records = reader.records
            first = True
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    complete = True
                    break
                except (McapError, ValueError, EOFError, OSError, Exception) as e:
                    if first:
                        raise RecordingError(f"{src}: not an MCAP file ({type(e).__name__}: {e})") from e
                    error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                    break
                if first:
                    w.start(profile=getattr(rec, "profile", PROFILE), library="hyloc recover")
                    first = False
                if isinstance(rec, Metadata):  # e.g. the recorder's config: keep it
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    if rec.channel_id not in channel_map:
                        sid = 0
                        if ch.schema_id:
                            if ch.schema_id not in schema_map:
                                s = schemas[ch.schema_id]
                                schema_map[ch.schema_id] = w.register_schema(s.name, s.encoding, s.data)
                            sid = schema_map[ch.schema_id]
                        channel_map[rec.channel_id] = w.register_channel(
                            ch.topic, ch.message_encoding, sid, dict(ch.metadata))
                    w.add_message(channel_map[rec.channel_id], log_time=rec.log_time, data=rec.data,
                                  publish_time=rec.publish_time, sequence=rec.sequence)
                    n += 1
            if first:
                raise RecordingError(f"{src}: empty file, nothing to recover")
            w.add_metadata("hyloc.recovered", {"source": str(src), "complete": str(complete), "error": error})
            w.finish()
        except BaseException:
            out.close()
            dst.unlink(missing_ok=True)
            raise
    return RecoverReport(messages=n, channels=len(channel_map), complete=complete, error=error)
