"""Read a Foxglove-typed MCAP back: each message decoded with the protobuf schema its file carries (what the
Foxglove app does). Needs the `protobuf` package."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from common.errors import RecordingError


@dataclass(frozen=True)
class FoxgloveRecord:
    topic: str
    schema: str  # e.g. "foxglove.PoseInFrame"
    log_time_ns: int
    message: Any  # a protobuf message of `schema`


def message_class(schema_name: str, schema_data: bytes) -> Any:
    """The protobuf message class of a schema record (a serialised FileDescriptorSet)."""
    try:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    except ImportError as e:
        raise RecordingError("reading a Foxglove export needs the `protobuf` package (pip install protobuf)") from e
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def read_foxglove(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[FoxgloveRecord]:
    """The protobuf messages of a Foxglove MCAP in log-time order. RecordingError naming the file when it is
    missing, unreadable, or has a channel that is not protobuf (e.g. a hyloc msgpack recording)."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: Foxglove MCAP not found")
    classes: dict[int, Any] = {}
    with open(p, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            for schema, channel, msg in reader.iter_messages(topics=list(topics) if topics is not None else None,
                                                             log_time_order=True):
                if schema is None or schema.encoding != "protobuf":
                    raise RecordingError(
                        f"{p}: channel {channel.topic}: expected a protobuf Foxglove schema (a file written by "
                        f"`hyloc export foxglove`), found {channel.message_encoding!r} with schema "
                        f"{schema.name if schema else None!r}")
                cls = classes.get(schema.id)
                if cls is None:
                    cls = classes[schema.id] = message_class(schema.name, schema.data)
                yield FoxgloveRecord(channel.topic, schema.name, msg.log_time, cls.FromString(msg.data))
        except RecordingError:
            raise
        except Exception as e:  # the mcap library raises many types; protobuf raises DecodeError
            raise RecordingError(f"{p}: not a readable Foxglove MCAP ({type(e).__name__}: {e})") from e
