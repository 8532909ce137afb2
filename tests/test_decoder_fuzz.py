"""Property-based fuzzing of every bus decoder (issue 11, bad input on the bus).

For every message type in the registry (`MESSAGE_TYPES`, so a new type is fuzzed without touching this
file), plus `decode_message` and `peek_header`: random bytes, truncated and bit-flipped valid payloads,
and valid msgpack that is wrong — an unknown schema, a wrong version, a missing or an extra field, a
value of the wrong type, an array whose declared shape or dtype disagrees with its bytes, NaN/inf in a
pose, a covariance, a point or a float scalar, declared sizes far beyond the payload.

Property: a decoder returns a message of its type that keeps its own invariants (checked field by field
against the type's specs, and by re-encoding: the bytes decode to the same bytes again), or raises
`DecodeError`; never any other exception. The oversize limit of the typed subscription path
(BusConfig.max_message_bytes) is tried at the end: it refuses before decoding.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import struct
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.bus import DEFAULT_MAX_MESSAGE_BYTES, BusConfig, Received, ServiceStats, TypedDecoder
from common.errors import DecodeError
from common.geometry import Pose
from common.messages import (
    COMPONENT_ARRAYS,
    INT64_LIMIT,
    MESSAGE_TYPES,
    ArraySpec,
    ComponentsSpec,
    EventsSpec,
    Message,
    PointCloud,
    PoseSpec,
    ScalarSpec,
    SeedComponent,
    decode_message,
    peek_header,
)
from tests.test_messages import ALL_SAMPLES

SCHEMAS = sorted(MESSAGE_TYPES)
FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# a few good messages of every type to mutate: the golden ones and their variants (tests/test_messages.py)
SAMPLES: dict[str, list[Message]] = {s: [m for m in ALL_SAMPLES if s == m.SCHEMA] for s in SCHEMAS}
DTYPES = ["<f4", "<f8", "|u1", "<u2", "<i4", "<i8", "|i1", "|b1", ">f4", ">f8", "<c8", "|O", "<U3", "|S4", "|V4",
          "<M8[ns]", "f4,f4", "(2,)f4", "=f8", "float32", "", "nonsense", "<f16"]
NASTY_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0, -0.0]

# any msgpack-able value: what a wrong field may hold
LEAVES = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True)
          | st.text(max_size=8) | st.binary(max_size=16))
VALUES = st.recursive(LEAVES, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids,
                                                                                          max_size=4), max_leaves=8)


def test_every_registered_type_has_samples_to_mutate() -> None:
    assert SCHEMAS and all(SAMPLES[s] for s in SCHEMAS), {s: len(v) for s, v in SAMPLES.items()}


# ---------------------------------------------------------------- the property
def check_invariants(m: Message) -> None:
    """What a decoded message guarantees (common/messages.py module docstring), field by field."""
    assert isinstance(m.stamp_ns, int) and 0 <= m.stamp_ns < INT64_LIMIT
    assert isinstance(m.seq, int) and -INT64_LIMIT <= m.seq < INT64_LIMIT
    assert isinstance(m.frame_id, str)
    sizes: dict[str, int] = {}
    for f in dataclasses.fields(m):
        spec, value = f.metadata.get("spec"), getattr(m, f.name)
        if spec is None:
            continue
        if isinstance(spec, ArraySpec):
            if value is None:
                assert spec.optional, f.name
                continue
            assert isinstance(value, np.ndarray) and value.dtype == np.dtype(spec.dtype), f.name
            assert value.ndim == len(spec.shape), f.name
            for dim, s in zip(value.shape, spec.shape, strict=True):
                assert dim == s if isinstance(s, int) else sizes.setdefault(s, dim) == dim, (f.name, value.shape)
            if spec.finite and value.dtype.kind == "f":
                assert np.all(np.isfinite(value)), f.name
        elif isinstance(spec, PoseSpec):
            if value is None:
                assert spec.optional, f.name
                continue
            assert isinstance(value, Pose) and np.all(np.isfinite(value.position)), f.name
            assert abs(float(np.linalg.norm(value.quaternion)) - 1.0) <= 1e-3, f.name
        elif isinstance(spec, ScalarSpec):
            if value is None:
                assert spec.optional, f.name
                continue
            if spec.kind is int:
                assert isinstance(value, int) and not isinstance(value, bool) and 0 <= value < INT64_LIMIT, f.name
            elif spec.kind is float:
                assert isinstance(value, float) and math.isfinite(value), f.name
            else:
                assert isinstance(value, spec.kind), f.name
            assert spec.choices is None or value in spec.choices, f.name
        elif isinstance(spec, EventsSpec):
            assert isinstance(value, tuple) and all(isinstance(e, dict) for e in value), f.name
        elif isinstance(spec, ComponentsSpec):
            assert isinstance(value, tuple) and 1 <= len(value) <= spec.max_items, f.name
            assert abs(math.fsum(c.weight for c in value) - 1.0) <= 1e-6, f.name
            for c in value:
                assert isinstance(c, SeedComponent) and isinstance(c.weight, float), f.name
                assert math.isfinite(c.weight) and c.weight > 0, f.name
                for k, a in COMPONENT_ARRAYS.items():
                    arr = getattr(c, k)
                    assert arr.dtype == np.dtype(a.dtype) and arr.shape == a.shape and np.all(np.isfinite(arr)), k
                assert abs(float(np.linalg.norm(c.quaternion)) - 1.0) <= 1e-3, f.name
    # the message is self-consistent: its own bytes decode to the same bytes
    again = type(m).decode(m.encode())
    assert again.encode() == m.encode()


def decodes_or_refuses(decode: Callable[[bytes], Any], payload: bytes) -> Any:
    """The property: `decode(payload)` gives a valid message (returned) or DecodeError (None)."""
    try:
        m = decode(payload)
    except DecodeError:
        return None
    if isinstance(m, Message):
        check_invariants(m)
    return m


def every_decoder(schema: str) -> list[Callable[[bytes], Any]]:
    return [MESSAGE_TYPES[schema].decode, decode_message, peek_header]


# ---------------------------------------------------------------- bytes-level fuzz
@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(payload=st.binary(max_size=300))
def test_random_bytes(schema: str, payload: bytes) -> None:
    for decode in every_decoder(schema):
        decodes_or_refuses(decode, payload)


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(data=st.data())
def test_truncated_valid_messages(schema: str, data: st.DataObject) -> None:
    payload = data.draw(st.sampled_from(SAMPLES[schema])).encode()
    cut = data.draw(st.integers(0, len(payload) - 1))
    for decode in every_decoder(schema)[:2]:  # peek_header may well read a truncated body's header
        assert decodes_or_refuses(decode, payload[:cut]) is None, f"a truncation at {cut} of {len(payload)} decoded"


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(data=st.data())
def test_bit_flipped_valid_messages(schema: str, data: st.DataObject) -> None:
    payload = bytearray(data.draw(st.sampled_from(SAMPLES[schema])).encode())
    for bit in data.draw(st.lists(st.integers(0, 8 * len(payload) - 1), min_size=1, max_size=8)):
        payload[bit // 8] ^= 1 << (bit % 8)
    for decode in every_decoder(schema):
        decodes_or_refuses(decode, bytes(payload))


# ---------------------------------------------------------------- msgpack-level fuzz (valid msgpack, wrong content)
def wire(data: st.DataObject, schema: str) -> dict[str, Any]:
    return copy.deepcopy(data.draw(st.sampled_from(SAMPLES[schema])).to_wire())


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(data=st.data())
def test_unknown_schema_or_wrong_version(schema: str, data: st.DataObject) -> None:
    w = wire(data, schema)
    if data.draw(st.booleans()):
        w["schema"] = data.draw(st.text(max_size=12).filter(lambda s: s != schema))
    else:
        w["version"] = data.draw(st.integers(-(2**63), 2**64 - 1).filter(  # a version the type does not read
            lambda v: v not in MESSAGE_TYPES[schema].decodable_versions()))
    for decode in every_decoder(schema)[:2]:
        assert decodes_or_refuses(decode, pack(w)) is None


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(data=st.data())
def test_missing_or_extra_fields(schema: str, data: st.DataObject) -> None:
    w = wire(data, schema)
    cls = MESSAGE_TYPES[schema]
    if data.draw(st.booleans()):
        gone = data.draw(st.sampled_from(sorted(w)))
        del w[gone]
        got = decodes_or_refuses(cls.decode, pack(w))
        # only a field with a default may be missing (an older publisher); a header field never
        defaults = {f.name for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING
                    and isinstance(f.metadata.get("spec"), ScalarSpec | EventsSpec)}
        assert got is None or gone in defaults, f"{schema} decoded without {gone!r}"
    else:  # an unknown key is ignored (forward compatibility): the message decodes as it was
        key = data.draw(st.text(min_size=1, max_size=10).filter(lambda k: k not in w))
        w[key] = data.draw(VALUES)
        got = decodes_or_refuses(cls.decode, pack(w))
        assert got is not None, f"{schema} refused an extra key {key!r}"
    decodes_or_refuses(decode_message, pack(w))


def field_paths(w: dict[str, Any]) -> list[tuple[Any, ...]]:
    """Every place in a wire map a value sits: top-level keys, array members, pose members and elements, and
    the same inside the maps of a list (a seed's components, replay events)."""
    out: list[tuple[Any, ...]] = []
    for k, v in w.items():
        out.append((k,))
        if isinstance(v, dict):
            for k2, v2 in v.items():
                out.append((k, k2))
                if isinstance(v2, list):
                    out += [(k, k2, i) for i in range(len(v2))]
        elif isinstance(v, list):
            for i, item in enumerate(v):
                out.append((k, i))
                if isinstance(item, dict):
                    out += [(k, i, *p) for p in field_paths(item)]
    return out


def put(w: Any, path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        w = w[p]
    w[path[-1]] = value


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(data=st.data())
def test_wrong_types_anywhere(schema: str, data: st.DataObject) -> None:
    w = wire(data, schema)
    put(w, data.draw(st.sampled_from(field_paths(w))), data.draw(VALUES))
    for decode in every_decoder(schema):
        decodes_or_refuses(decode, pack(w))


def array_fields(schema: str) -> list[str]:
    return [f.name for f in MESSAGE_TYPES[schema]._body_fields() if isinstance(f.metadata["spec"], ArraySpec)]


ARRAY_SCHEMAS = [s for s in SCHEMAS if array_fields(s)]


@pytest.mark.parametrize("schema", ARRAY_SCHEMAS)
@FUZZ
@given(data=st.data())
def test_arrays_whose_shape_or_dtype_disagrees_with_their_bytes(schema: str, data: st.DataObject) -> None:
    w = wire(data, schema)
    names = [n for n in array_fields(schema) if w[n] is not None]
    if not names:
        return
    name = data.draw(st.sampled_from(names))
    arr = w[name]
    what = data.draw(st.sampled_from(["shape", "dtype", "data", "huge"]))
    if what == "shape":
        arr["shape"] = data.draw(st.lists(st.integers(-3, 2**40) | st.booleans() | st.floats(), max_size=5)
                                 .filter(lambda s: s != arr["shape"]))
    elif what == "dtype":
        arr["dtype"] = data.draw(st.sampled_from(DTYPES) | st.text(max_size=6))
    elif what == "data":
        n = len(arr["data"])
        arr["data"] = data.draw(st.binary(max_size=n + 16).filter(lambda b: len(b) != n))
    else:  # a declared size far beyond the bytes (a reader must not allocate it) or numpy's limits
        arr["shape"] = data.draw(st.sampled_from([[2**62, 3], [0, 2**61, 2**61], [1] * 33, [2**31, 2**31, 3],
                                                  [0] * 64]))
    spec_shape = next(f.metadata["spec"] for f in MESSAGE_TYPES[schema]._body_fields() if f.name == name)
    for decode in every_decoder(schema)[:2]:
        got = decodes_or_refuses(decode, pack(w))
        if got is not None:  # only a change numpy reads the same way (`=f8` is `<f8` here) may decode
            assert getattr(got, name).dtype == np.dtype(spec_shape.dtype)


@pytest.mark.parametrize("dtype", [",", "(", "i4,", "f8,f8", "(2,)f4", "<f4 ", "O", "U8", "V4"])
def test_dtype_strings_numpy_parses_otherwise_are_refused(dtype: str) -> None:
    """Found by the fuzz above: numpy's dtype parser raises SyntaxError on ","; and "f8,f8" or "(2,)f4" would
    be structured or sub-array types. Only a plain little-endian numeric dtype string decodes."""
    from common.messages import decode_array

    with pytest.raises(DecodeError, match=r"where: (unknown dtype|expected a little-endian numeric dtype)"):
        decode_array({"dtype": dtype, "shape": [1], "data": b"\0" * 8}, "where")


def float_places(w: dict[str, Any], schema: str) -> list[tuple[str, tuple[Any, ...]]]:
    """('scalar' | 'pose' | 'array', path) of every float a wire map carries."""
    cls = MESSAGE_TYPES[schema]
    out: list[tuple[str, tuple[Any, ...]]] = []
    for f in cls._body_fields():
        spec, v = f.metadata["spec"], w.get(f.name)
        if v is None:
            continue
        if isinstance(spec, ScalarSpec) and spec.kind is float:
            out.append(("scalar", (f.name,)))
        elif isinstance(spec, PoseSpec):
            out += [("pose", (f.name, part, i)) for part, n in (("position", 3), ("orientation", 4)) for i in range(n)]
        elif isinstance(spec, ArraySpec) and np.dtype(spec.dtype).kind == "f" and v["data"]:
            out.append(("array", (f.name,)))
        elif isinstance(spec, ComponentsSpec):
            for i in range(len(v)):
                out += [("scalar", (f.name, i, "weight")), *(("array", (f.name, i, k)) for k in COMPONENT_ARRAYS)]
    return out


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(data=st.data())
def test_nan_and_inf_in_poses_covariances_points_and_scalars(schema: str, data: st.DataObject) -> None:
    w = wire(data, schema)
    places = float_places(w, schema)
    if not places:
        return
    kind, path = data.draw(st.sampled_from(places))
    bad = data.draw(st.sampled_from(NASTY_FLOATS[:3]))
    if kind == "array":
        arr = w
        for p in path:
            arr = arr[p]
        a = np.frombuffer(arr["data"], dtype=arr["dtype"]).copy()
        a.flat[data.draw(st.integers(0, a.size - 1))] = bad
        arr["data"] = a.tobytes()
    else:
        put(w, path, bad)
    cls = MESSAGE_TYPES[schema]
    got = decodes_or_refuses(cls.decode, pack(w))
    decodes_or_refuses(decode_message, pack(w))
    # non-finite is refused everywhere but in a cloud's points (a lidar's "no return": the consumers drop it)
    if (cls, path[0]) == (PointCloud, "points"):
        assert got is not None and not np.all(np.isfinite(got.points))
    else:
        assert got is None, f"{schema}.{'.'.join(map(str, path))} = {bad} decoded"


@pytest.mark.parametrize("schema", SCHEMAS)
@FUZZ
@given(data=st.data())
def test_out_of_range_integers(schema: str, data: st.DataObject) -> None:
    w = wire(data, schema)
    cls = MESSAGE_TYPES[schema]
    ints = ["stamp_ns", *(f.name for f in cls._body_fields()
                          if isinstance(f.metadata["spec"], ScalarSpec) and f.metadata["spec"].kind is int)]
    name = data.draw(st.sampled_from(ints))
    w[name] = data.draw(st.integers(-(2**63), -1) | st.integers(2**63, 2**64 - 1))
    assert decodes_or_refuses(cls.decode, pack(w)) is None


# ---------------------------------------------------------------- oversize
def test_declared_lengths_beyond_the_payload_are_refused_without_allocating() -> None:
    """msgpack headers that declare 4 GiB of bytes, 2**32 map entries or array elements in a short payload."""
    for payload in (b"\xdb\xff\xff\xff\xff" + b"x" * 8,  # str32 of 4 GiB
                    b"\xc6\xff\xff\xff\xff" + b"x" * 8,  # bin32
                    b"\xdf\xff\xff\xff\xff" + b"\xa1a\x01",  # map32 of 2**32 entries
                    b"\xdd\xff\xff\xff\xff\x01"):  # array32
        for schema in SCHEMAS:
            for decode in every_decoder(schema):
                assert decodes_or_refuses(decode, payload) is None


def big_cloud(n: int) -> bytes:
    return PointCloud(stamp_ns=1, points=np.zeros((n, 3), np.float32), intensity=np.zeros(n, np.uint8),
                      ring=np.zeros(n, np.uint8)).encode()


def test_the_default_limit_takes_the_largest_legitimate_message_with_margin() -> None:
    # an HDL-32E scan (NCLT's lidar) has at most ~70 000 points a revolution at 10 Hz: 14 bytes each on the wire
    hdl32 = len(big_cloud(70_000))
    assert BusConfig.model_validate({}).max_message_bytes == DEFAULT_MAX_MESSAGE_BYTES >= 8 * hdl32
    # and a 128-beam lidar's single-return scan (128 x 2048 points) still passes
    assert len(big_cloud(128 * 2048)) < DEFAULT_MAX_MESSAGE_BYTES


def test_oversize_is_refused_before_decoding_counted_and_logged_with_key_size_and_limit(caplog) -> None:
    stats = ServiceStats()
    calls: list[int] = []

    def decode(payload: bytes) -> PointCloud:
        calls.append(len(payload))
        return PointCloud.decode(payload)

    limit = 10_000
    dec = TypedDecoder(decode, stats, max_bytes=limit, period_s=3600.0)
    ok, big = big_cloud(100), big_cloud(1000)  # 1.4 kB and 14 kB
    caplog.set_level(logging.WARNING, logger="hyloc.bus")
    assert dec(Received("hyloc/r/lidar/points", ok, "", 0)) is not None
    for _ in range(3):
        assert dec(Received("hyloc/r/lidar/points", big, "", 0)) is None
    assert dec(Received("hyloc/r/lidar/points", struct.pack("<I", 7) * 3000, "", 0)) is None  # garbage, oversize
    assert calls == [len(ok)], "an oversize payload reached the decoder"
    assert stats.bad == 4
    logged = [r.getMessage() for r in caplog.records]
    assert len(logged) == 1, logged  # rate-limited per key
    assert "hyloc/r/lidar/points" in logged[0] and f"{len(big)} bytes" in logged[0] and f"limit {limit}" in logged[0]
    # exactly at the limit is allowed
    assert TypedDecoder(PointCloud.decode, ServiceStats(), max_bytes=len(big))(Received("k", big, "", 0)) is not None
