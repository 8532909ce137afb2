"""The zenoh-cli decoder entry point (`zenoh_cli.codecs.decoders`, name `hyloc`).

zenoh-cli calls `decoder(key_expr, payload_bytes)` for every sample and prints the returned string with its
`--line` format; a decoder that raises gets a logged traceback and the sample is dropped. So this adapter
returns a one-line error for anything it cannot summarise, also for a failure no test foresaw.
"""

from __future__ import annotations

from typing import Any

from services.zenoh_codec.summary import clip, summarize


def decode(key: Any, value: bytes) -> str:
    """key: a zenoh.KeyExpr (or str); value: the sample's payload bytes -> the summary line."""
    k = str(key)
    try:
        return summarize(k, value)
    except Exception as e:  # a bug in a summary must cost one line, not the user's stream (see module doc)
        return f"{k} hyloc: decoder failed on {len(value)} bytes: {type(e).__name__}: {clip(str(e))}"
