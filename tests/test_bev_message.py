"""BevImage's window_reset / reset_reason (a DESIGN §4 addition): round trip, defaults, and payloads from
before the fields existed still decode (as no reset)."""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.errors import DecodeError
from common.messages import BevImage, decode_message, json_schema

GOLDEN = Path(__file__).parent / "fixtures" / "golden"


def bev(**kw: object) -> BevImage:
    return BevImage(stamp_ns=5, image=np.arange(6, dtype=np.uint8).reshape(2, 3), resolution_m=0.5, size_m=1.0,
                    z_min_m=-2.0, z_max_m=8.0, n_scans=1, source_stamp_ns=5, **kw)  # type: ignore[arg-type]


def test_reset_fields_round_trip() -> None:
    m = bev(window_reset=True, reset_reason="odometry gap of 1.2 s")
    got = BevImage.decode(m.encode())
    assert got.window_reset is True and got.reset_reason == "odometry gap of 1.2 s"
    assert bev().window_reset is False and bev().reset_reason == ""
    wire = msgpack.unpackb(m.encode(), raw=False)
    assert list(wire)[-2:] == ["window_reset", "reset_reason"]  # added at the end
    props = json_schema(BevImage)["properties"]
    assert props["window_reset"] == {"type": "boolean"} and props["reset_reason"] == {"type": "string"}


def test_payload_from_before_the_reset_fields_decodes_as_no_reset() -> None:
    old = (GOLDEN / "bev_image_before_reset_fields.msgpack").read_bytes()
    assert "window_reset" not in msgpack.unpackb(old, raw=False)
    m = decode_message(old)
    assert isinstance(m, BevImage) and m.window_reset is False and m.reset_reason == ""
    assert m.n_scans == 10 and m.image.shape == (3, 4)
    # and the current golden (with the fields) carries the same content otherwise
    new = BevImage.decode((GOLDEN / "BevImage.msgpack").read_bytes())
    np.testing.assert_array_equal(new.image, m.image)
    assert (new.source_stamp_ns, new.window_reset) == (m.source_stamp_ns, False)


def test_wrong_types_are_decode_errors() -> None:
    wire = msgpack.unpackb(bev().encode(), raw=False)
    for key, value in (("window_reset", 1), ("reset_reason", None)):
        with pytest.raises(DecodeError, match=f"BevImage.{key}"):
            BevImage.decode(msgpack.packb({**wire, key: value}, use_bin_type=True))
