"""Decode a payload as the message its key carries (DESIGN §4's table, `common/topics.SCHEMA_OF`).

The one decoding rule of the tools that see only a key and a payload — the zenoh-cli decoder, the Foxglove export
and bridge, the TUM export: on a data key the payload must be that key's message, so a message on the wrong key is
a DecodeError (e.g. a PoseStamped on `mcl/pose` is never drawn or scored as an estimate); on a key the table does
not name, the header's schema decides. Pure: no Zenoh, no files.
"""

from __future__ import annotations

from common import topics
from common.messages import MESSAGE_TYPES, Message, decode_message


def message_type(key: str) -> type[Message] | None:
    """The message a data key carries (`hyloc/<robot>/lidar/points` -> PointCloud); None if the key does not say."""
    parsed = topics.suffix_of(key)
    schema = topics.SCHEMA_OF.get(parsed[1]) if parsed else None
    return MESSAGE_TYPES[schema] if schema else None


def decode_on_key(key: str, payload: bytes | bytearray | memoryview) -> Message:
    """The message of `payload` seen on `key`: the key's message type, else any type by the header.
    DecodeError (naming schema and field; the caller names the key) on garbage, another schema or version."""
    cls = message_type(key)
    return cls.decode(payload) if cls is not None else decode_message(payload)
