"""Every bus message (DESIGN §4): frozen dataclasses with symmetric `encode()` / `decode()`.

Wire format: a msgpack map (packed with use_bin_type=True, unpacked with raw=False) that starts
with the common header `schema`, `version`, `stamp_ns`, `seq`, `frame_id`, followed by the
message's own fields in declaration order. Arrays travel as
`{"dtype": "<f4", "shape": [N, 3], "data": <bytes>}` (little-endian, C order) and decode with
`np.frombuffer` (zero-copy, read-only views of the payload). Poses travel as
`{"position": [x, y, z], "orientation": [x, y, z, w]}` (float64).

Decoding validates everything: garbage, a wrong schema, a wrong version, a missing field, a wrong
dtype or shape raise `DecodeError` naming the schema and field. Keys the decoder does not know are
ignored, so a later minor addition of a field does not break old readers (fields are added, never
renamed; a breaking change bumps the version).

Values a decoded message guarantees (tests/test_decoder_fuzz.py fuzzes every type for them): integers
in int64 (stamps and counts >= 0); float scalars, poses and float arrays finite — except the points of
a PointCloud, where a non-finite point is a lidar's "no return" that the consumers drop and count (bev,
mcl); checking them here would cost a pass over every scan and drop the whole scan for one point.
"""

from __future__ import annotations

import dataclasses
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

from common.errors import DecodeError
from common.geometry import Pose

HEADER_KEYS = ("schema", "version", "stamp_ns", "seq", "frame_id")
INT64_LIMIT = 2**63
STATUS_VALUES = ("initialising", "converging", "localised", "lost")
#: the most components a PoseSeed may carry on the wire (System 1's default K is 5; headroom for other K)
MAX_SEED_COMPONENTS = 16
#: weights of a PoseSeed's components sum to 1 within this
WEIGHT_SUM_TOLERANCE = 1e-6

M = TypeVar("M", bound="Message")


# ---------------------------------------------------------------- field specifications
@dataclass(frozen=True)
class ArraySpec:
    """An array field: exact dtype, and a shape whose entries are ints or names.

    A name ("N", "H", ...) matches any size but must agree across the fields of one message
    (the intensity of a cloud has as many entries as its points).
    """

    dtype: str
    shape: tuple[int | str, ...]
    optional: bool = False
    finite: bool = True  # float arrays: reject NaN/inf on decode (PointCloud.points opts out, see above)


@dataclass(frozen=True)
class ScalarSpec:
    kind: type  # int, float, str, bool
    choices: tuple[Any, ...] | None = None
    optional: bool = False


@dataclass(frozen=True)
class PoseSpec:
    optional: bool = False


@dataclass(frozen=True)
class EventsSpec:
    """A list of small maps (str keys, scalar values), e.g. replay events."""


@dataclass(frozen=True)
class ComponentsSpec:
    """A list of 1..max_items weighted pose components (`SeedComponent`), each a map {weight, position,
    position_cov, quaternion, orientation_cov} with the arrays as array maps; weights sum to 1. A field of
    this kind exists on the wire from message version `since` on: an older payload has none (the message
    then makes its one component from its top-level fields)."""

    max_items: int = MAX_SEED_COMPONENTS
    since: int = 2


Spec = ArraySpec | ScalarSpec | PoseSpec | EventsSpec | ComponentsSpec


def _arr(dtype: str, *shape: int | str, optional: bool = False, finite: bool = True) -> Any:
    return field(metadata={"spec": ArraySpec(dtype, tuple(shape), optional, finite)})


def _scalar(kind: type, default: Any = dataclasses.MISSING, choices: tuple[Any, ...] | None = None,
            optional: bool = False) -> Any:
    return field(default=default, metadata={"spec": ScalarSpec(kind, choices, optional)})


def _pose(optional: bool = False) -> Any:
    return field(metadata={"spec": PoseSpec(optional)})


def _events() -> Any:
    return field(default=(), metadata={"spec": EventsSpec()})


def _components() -> Any:
    return field(default=(), metadata={"spec": ComponentsSpec()})


# ---------------------------------------------------------------- value codecs
def encode_array(a: NDArray[Any]) -> dict[str, Any]:
    """numpy array -> the wire map (little-endian, C order)."""
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


_DTYPE_STR = re.compile(r"[<>|=]?[a-zA-Z]\d{0,2}")


def decode_array(obj: Any, where: str) -> NDArray[Any]:
    """The wire map -> a read-only numpy view of its bytes. DecodeError names `where`."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise DecodeError(f"{where}: expected an array map {{dtype, shape, data}}, found {_describe(obj)}")
    dt, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dt, str) or not isinstance(shape, list) or not isinstance(data, bytes):
        raise DecodeError(f"{where}: array map has wrong member types "
                          f"(dtype {type(dt).__name__}, shape {type(shape).__name__}, data {type(data).__name__})")
    # only what encode_array writes (numpy's dtype parser takes far more, and raises SyntaxError on some: ",")
    if not _DTYPE_STR.fullmatch(dt):
        raise DecodeError(f"{where}: unknown dtype {dt!r} (expected a numpy dtype string such as '<f4' or '|u1')")
    try:
        dtype = np.dtype(dt)
    except (TypeError, ValueError) as e:
        raise DecodeError(f"{where}: unknown dtype {dt!r}") from e
    if dtype.kind not in "biuf" or dtype.byteorder == ">":
        raise DecodeError(f"{where}: expected a little-endian numeric dtype, found {dt!r}")
    # bool is an int to Python but not a size; numpy refuses more than 64 dims and sizes past intp
    if len(shape) > 32 or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**62
                                  for s in shape):
        raise DecodeError(f"{where}: shape must be at most 32 non-negative ints, found {shape!r}")
    n = math.prod(shape)
    if len(data) != n * dtype.itemsize:
        raise DecodeError(f"{where}: shape {tuple(shape)} of {dt} needs {n * dtype.itemsize} bytes, "
                          f"found {len(data)}")
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError as e:  # an empty array with a dimension numpy cannot index, e.g. (0, 2**61, 2**61)
        raise DecodeError(f"{where}: shape {tuple(shape)} is not a numpy array shape ({e})") from e


def encode_pose(p: Pose) -> dict[str, Any]:
    return {"position": [float(v) for v in p.position], "orientation": [float(v) for v in p.quaternion]}


def decode_pose(obj: Any, where: str) -> Pose:
    if not isinstance(obj, dict) or "position" not in obj or "orientation" not in obj:
        raise DecodeError(f"{where}: expected a pose map {{position, orientation}}, found {_describe(obj)}")
    pos, ori = obj["position"], obj["orientation"]
    if (not isinstance(pos, list) or len(pos) != 3 or not isinstance(ori, list) or len(ori) != 4
            or not all(isinstance(v, float | int) and not isinstance(v, bool) for v in pos + ori)):
        raise DecodeError(f"{where}: expected position [3 floats] and orientation [4 floats x, y, z, w], "
                          f"found {pos!r} and {ori!r}")
    norm = math.hypot(*(float(v) for v in ori))  # hypot: no overflow warning on 1e200s
    if not math.isfinite(norm) or abs(norm - 1.0) > 1e-3:
        raise DecodeError(f"{where}: orientation must be a finite unit quaternion, found norm {norm:.6g}")
    position = np.asarray(pos, dtype=np.float64)
    if not np.all(np.isfinite(position)):
        raise DecodeError(f"{where}: position must be finite, found {pos!r}")
    return Pose(position, np.asarray(ori, dtype=np.float64))


def _describe(obj: Any) -> str:
    if isinstance(obj, bytes | str):
        return f"{type(obj).__name__} of length {len(obj)}"
    if isinstance(obj, dict):
        return f"map with keys {sorted(map(str, obj))[:8]}"
    return type(obj).__name__


# ---------------------------------------------------------------- seed components
#: a SeedComponent's arrays, in wire order (all float64, finite)
COMPONENT_ARRAYS: dict[str, ArraySpec] = {
    "position": ArraySpec("<f8", (3,)), "position_cov": ArraySpec("<f8", (3, 3)),
    "quaternion": ArraySpec("<f8", (4,)), "orientation_cov": ArraySpec("<f8", (3, 3)),
}
COMPONENT_KEYS = ("weight", *COMPONENT_ARRAYS)


def _check_component(values: dict[str, Any], where: str, exc: type[Exception]) -> dict[str, Any]:
    """Validate one component's fields (weight finite > 0; arrays float64 of their shapes, finite; quaternion
    unit) -> the converted values. Errors are `exc` naming `where.field`."""
    w = values["weight"]
    if not isinstance(w, float | int | np.floating | np.integer) or isinstance(w, bool):
        raise exc(f"{where}.weight: expected a float, found {type(w).__name__} {w!r}")
    if not math.isfinite(float(w)) or float(w) <= 0.0:
        raise exc(f"{where}.weight: expected a finite weight > 0, found {w!r}")
    out: dict[str, Any] = {"weight": float(w)}
    for name, spec in COMPONENT_ARRAYS.items():
        arr = np.asarray(values[name])
        if arr.dtype != np.dtype(spec.dtype):
            if exc is DecodeError:  # on the wire the dtype is exact, as for every array field
                raise exc(f"{where}.{name}: expected dtype {np.dtype(spec.dtype).str}, found {arr.dtype.str}")
            try:
                arr = arr.astype(spec.dtype)
            except (TypeError, ValueError) as e:
                raise exc(f"{where}.{name}: expected numbers, found {arr.dtype}") from e
        _check_shape(arr, spec, {}, where + "." + name, exc)
        if not np.all(np.isfinite(arr)):
            raise exc(f"{where}.{name}: expected finite values, found {arr.tolist()}")
        out[name] = arr
    norm = math.hypot(*(float(v) for v in out["quaternion"]))
    if abs(norm - 1.0) > 1e-3:
        raise exc(f"{where}.quaternion: expected a unit quaternion (x, y, z, w), found norm {norm:.6g}")
    return out


@dataclass(frozen=True, eq=False)
class SeedComponent:
    """One weighted Gaussian of a PoseSeed (version 2), in `map`: weight (finite, > 0; a seed's weights sum to
    1), position (3,) m, position_cov (3, 3) m², quaternion (4,) x, y, z, w, orientation_cov (3, 3) rad² over
    roll, pitch, yaw. Compared by value (exact weight and array bytes)."""

    weight: float
    position: NDArray[np.float64]
    position_cov: NDArray[np.float64]
    quaternion: NDArray[np.float64]
    orientation_cov: NDArray[np.float64]

    def __post_init__(self) -> None:
        for k, v in _check_component({k: getattr(self, k) for k in COMPONENT_KEYS}, "SeedComponent",
                                     ValueError).items():
            object.__setattr__(self, k, v)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SeedComponent):
            return NotImplemented
        return self.weight == other.weight and all(
            getattr(self, k).tobytes() == getattr(other, k).tobytes() for k in COMPONENT_ARRAYS)

    __hash__ = None  # type: ignore[assignment]  # mutable-looking arrays: not hashable, like ndarray

    def to_wire(self) -> dict[str, Any]:
        return {"weight": self.weight, **{k: encode_array(getattr(self, k)) for k in COMPONENT_ARRAYS}}

    @classmethod
    def from_wire(cls, obj: Any, where: str) -> SeedComponent:
        """A wire map -> a component; DecodeError naming `where.field`."""
        if not isinstance(obj, dict):
            raise DecodeError(f"{where}: expected a component map {{{', '.join(COMPONENT_KEYS)}}}, "
                              f"found {_describe(obj)}")
        for k in COMPONENT_KEYS:
            if k not in obj:
                raise DecodeError(f"{where}.{k}: missing field")
        values = {"weight": obj["weight"], **{k: decode_array(obj[k], f"{where}.{k}") for k in COMPONENT_ARRAYS}}
        return cls(**_check_component(values, where, DecodeError))


def _check_components(value: Any, spec: ComponentsSpec, where: str) -> tuple[SeedComponent, ...]:
    """A components value in a constructor: () or 1..max_items SeedComponents with weights summing to 1."""
    comps = tuple(value)
    if not comps:
        return comps
    if len(comps) > spec.max_items:
        raise ValueError(f"{where}: expected 1 to {spec.max_items} components, found {len(comps)}")
    for i, c in enumerate(comps):
        if not isinstance(c, SeedComponent):
            raise ValueError(f"{where}[{i}]: expected a SeedComponent, found {type(c).__name__}")
    total = math.fsum(c.weight for c in comps)
    if abs(total - 1.0) > WEIGHT_SUM_TOLERANCE:
        raise ValueError(f"{where}[0..{len(comps) - 1}].weight: expected weights summing to 1 within "
                         f"{WEIGHT_SUM_TOLERANCE:g}, found sum {total:.9g} of {[c.weight for c in comps]}")
    return comps


# ---------------------------------------------------------------- the base class
@dataclass(frozen=True, kw_only=True, eq=False)
class Message:
    """Common header. Subclasses set SCHEMA, VERSION and DEFAULT_FRAME and declare their fields.

    stamp_ns: sensor time of the data (int ns since the Unix epoch); seq: per-publisher counter
    (the bus publisher fills it in); frame_id: the frame the data is expressed in.
    """

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    #: older versions this type still decodes (encode always writes VERSION)
    OLD_VERSIONS: ClassVar[tuple[int, ...]] = ()
    DEFAULT_FRAME: ClassVar[str] = ""

    stamp_ns: int
    seq: int = 0
    frame_id: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.stamp_ns, int | np.integer) or self.stamp_ns < 0:
            raise ValueError(f"{self.SCHEMA}.stamp_ns: expected a non-negative int, found {self.stamp_ns!r}")
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        object.__setattr__(self, "seq", int(self.seq))
        if not self.frame_id:
            object.__setattr__(self, "frame_id", self.DEFAULT_FRAME)
        sizes: dict[str, int] = {}
        for f in self._body_fields():
            spec = f.metadata["spec"]
            value = getattr(self, f.name)
            where = f"{self.SCHEMA}.{f.name}"
            if isinstance(spec, ArraySpec):
                if value is None:
                    if not spec.optional:
                        raise ValueError(f"{where}: required array is None")
                    continue
                arr = np.asarray(value)
                if arr.dtype != np.dtype(spec.dtype):
                    arr = arr.astype(spec.dtype)
                _check_shape(arr, spec, sizes, where, ValueError)
                object.__setattr__(self, f.name, arr)
            elif isinstance(spec, PoseSpec):
                if value is None and spec.optional:
                    continue
                if not isinstance(value, Pose):
                    raise ValueError(f"{where}: expected a geometry.Pose, found {type(value).__name__}")
            elif isinstance(spec, ScalarSpec):
                _check_scalar(value, spec, where, ValueError)
                if spec.kind is float and value is not None:
                    object.__setattr__(self, f.name, float(value))
                elif spec.kind is int and value is not None:
                    object.__setattr__(self, f.name, int(value))
            elif isinstance(spec, EventsSpec):
                object.__setattr__(self, f.name, tuple(dict(e) for e in value))
            elif isinstance(spec, ComponentsSpec):
                object.__setattr__(self, f.name, _check_components(value, spec, where))

    @classmethod
    def _body_fields(cls) -> list[dataclasses.Field[Any]]:
        return [f for f in dataclasses.fields(cls) if "spec" in f.metadata]

    @classmethod
    def decodable_versions(cls) -> tuple[int, ...]:
        """The header versions `decode` accepts: the current one and OLD_VERSIONS."""
        return (*cls.OLD_VERSIONS, cls.VERSION)

    @classmethod
    def encoding(cls) -> str:
        """Zenoh encoding string: `application/msgpack;<Schema>/<version>`."""
        return f"application/msgpack;{cls.SCHEMA}/{cls.VERSION}"

    def to_wire(self) -> dict[str, Any]:
        """The msgpack-ready map (header first, then fields in declaration order)."""
        out: dict[str, Any] = {"schema": self.SCHEMA, "version": self.VERSION, "stamp_ns": self.stamp_ns,
                               "seq": self.seq, "frame_id": self.frame_id}
        for f in self._body_fields():
            spec, value = f.metadata["spec"], getattr(self, f.name)
            if isinstance(spec, ArraySpec):
                out[f.name] = None if value is None else encode_array(value)
            elif isinstance(spec, PoseSpec):
                out[f.name] = None if value is None else encode_pose(value)
            elif isinstance(spec, EventsSpec):
                out[f.name] = [dict(e) for e in value]
            elif isinstance(spec, ComponentsSpec):
                out[f.name] = [c.to_wire() for c in value]
            else:
                out[f.name] = value
        return out

    def encode(self) -> bytes:
        return msgpack.packb(self.to_wire(), use_bin_type=True)

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        """bytes -> message of this type; DecodeError on anything else."""
        return cls.from_wire(unpack_payload(payload, cls.SCHEMA or "message"))

    @classmethod
    def from_wire(cls: type[M], obj: Any) -> M:
        name = cls.SCHEMA
        header = _check_header(obj, name)
        if header["schema"] != cls.SCHEMA:
            raise DecodeError(f"{name}.schema: expected {cls.SCHEMA!r}, found {header['schema']!r}")
        version = header["version"]
        if version not in cls.decodable_versions():
            want = cls.VERSION if not cls.OLD_VERSIONS else f"one of {list(cls.decodable_versions())}"
            raise DecodeError(f"{name}.version: expected {want}, found {version!r}")
        kwargs: dict[str, Any] = {k: header[k] for k in ("stamp_ns", "seq", "frame_id")}
        sizes: dict[str, int] = {}
        for f in cls._body_fields():
            spec = f.metadata["spec"]
            where = f"{name}.{f.name}"
            if isinstance(spec, ComponentsSpec) and version < spec.since:
                continue  # not on the wire yet in this version: the message fills its default
            if f.name not in obj:
                if _may_be_missing(f):
                    continue
                raise DecodeError(f"{where}: missing field")
            raw = obj[f.name]
            if isinstance(spec, ArraySpec):
                if raw is None and spec.optional:
                    kwargs[f.name] = None
                    continue
                arr = decode_array(raw, where)
                if arr.dtype != np.dtype(spec.dtype):
                    raise DecodeError(f"{where}: expected dtype {np.dtype(spec.dtype).str}, found {arr.dtype.str}")
                _check_shape(arr, spec, sizes, where, DecodeError)
                if spec.finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                    bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
                    raise DecodeError(f"{where}: expected finite values, found {bad} NaN/inf of {arr.size}")
                kwargs[f.name] = arr
            elif isinstance(spec, PoseSpec):
                kwargs[f.name] = None if raw is None and spec.optional else decode_pose(raw, where)
            elif isinstance(spec, EventsSpec):
                if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
                    raise DecodeError(f"{where}: expected a list of maps, found {_describe(raw)}")
                kwargs[f.name] = tuple(raw)
            elif isinstance(spec, ComponentsSpec):
                if not isinstance(raw, list) or not 1 <= len(raw) <= spec.max_items:
                    found = f"a list of {len(raw)}" if isinstance(raw, list) else _describe(raw)
                    raise DecodeError(f"{where}: expected a list of 1 to {spec.max_items} component maps, "
                                      f"found {found}")
                kwargs[f.name] = tuple(SeedComponent.from_wire(c, f"{where}[{i}]") for i, c in enumerate(raw))
            else:
                _check_scalar(raw, spec, where, DecodeError)
                kwargs[f.name] = raw
        try:
            return cls(**kwargs)
        except ValueError as e:  # cross-field checks in subclasses
            raise DecodeError(str(e)) from e


def _check_shape(arr: NDArray[Any], spec: ArraySpec, sizes: dict[str, int], where: str,
                 exc: type[Exception]) -> None:
    want = "(" + ", ".join(str(s) for s in spec.shape) + ")"
    if arr.ndim != len(spec.shape):
        raise exc(f"{where}: expected shape {want}, found {tuple(arr.shape)}")
    for dim, s in zip(arr.shape, spec.shape, strict=True):
        if isinstance(s, int):
            if dim != s:
                raise exc(f"{where}: expected shape {want}, found {tuple(arr.shape)}")
        elif sizes.setdefault(s, dim) != dim:
            raise exc(f"{where}: expected shape {want} with {s}={sizes[s]} as in the other fields, "
                      f"found {tuple(arr.shape)}")


def _check_scalar(value: Any, spec: ScalarSpec, where: str, exc: type[Exception]) -> None:
    if value is None and spec.optional:
        return
    kind = spec.kind
    ok = (isinstance(value, int | np.integer) and not isinstance(value, bool)) if kind is int else \
        (isinstance(value, float | int | np.floating | np.integer) and not isinstance(value, bool)) \
        if kind is float else isinstance(value, kind)
    if not ok:
        raise exc(f"{where}: expected {kind.__name__}, found {type(value).__name__} {value!r}")
    # on decode only (a publisher is not made to crash on its own message; its subscribers refuse it):
    # counts and stamps are int64 downstream (numpy, MCAP), float scalars finite
    if exc is DecodeError and kind is int and not 0 <= value < INT64_LIMIT:
        raise exc(f"{where}: expected an int in [0, 2**63), found {value!r}")
    if exc is DecodeError and kind is float and value is not None and not math.isfinite(value):
        raise exc(f"{where}: expected a finite float, found {value!r}")
    if spec.choices is not None and value not in spec.choices:
        raise exc(f"{where}: expected one of {list(spec.choices)}, found {value!r}")


def _check_header(obj: Any, name: str) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise DecodeError(f"{name}: expected a msgpack map, found {_describe(obj)}")
    for key, kind in (("schema", str), ("version", int), ("stamp_ns", int), ("seq", int), ("frame_id", str)):
        if key not in obj:
            raise DecodeError(f"{name}.{key}: missing header field")
        if not isinstance(obj[key], kind) or isinstance(obj[key], bool):
            raise DecodeError(f"{name}.{key}: expected {kind.__name__}, found {type(obj[key]).__name__}")
    if not 0 <= obj["stamp_ns"] < INT64_LIMIT:
        raise DecodeError(f"{name}.stamp_ns: expected an int in [0, 2**63), found {obj['stamp_ns']}")
    if not -INT64_LIMIT <= obj["seq"] < INT64_LIMIT:
        raise DecodeError(f"{name}.seq: expected an int64, found {obj['seq']}")
    return obj


def unpack_payload(payload: bytes | bytearray | memoryview, what: str = "message") -> Any:
    """msgpack bytes -> Python object, DecodeError on garbage or trailing bytes."""
    try:
        return msgpack.unpackb(bytes(payload) if isinstance(payload, memoryview) else payload, raw=False)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as e:
        raise DecodeError(f"{what}: payload of {len(payload)} bytes is not a msgpack map ({e})") from e


def peek_header(payload: bytes) -> dict[str, Any]:
    """Read only the header (schema, version, stamp_ns, seq, frame_id) without touching the body.

    The recorder uses this to fill MCAP publish_time without decoding a 1 MB cloud.
    """
    up = msgpack.Unpacker(io.BytesIO(payload), raw=False, read_size=64)
    try:
        n = up.read_map_header()
        head: dict[str, Any] = {}
        for _ in range(min(n, len(HEADER_KEYS))):
            k = up.unpack()
            head[k] = up.unpack()
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, msgpack.OutOfData,
            ValueError, TypeError) as e:
        raise DecodeError(f"message: payload of {len(payload)} bytes has no msgpack header ({e})") from e
    return _check_header(head, str(head.get("schema", "message")))


# ---------------------------------------------------------------- the messages
@dataclass(frozen=True, kw_only=True, eq=False)
class PointCloud(Message):
    """One lidar scan. points (N, 3) float32 metres in `base_link`; intensity (N,) u8; ring (N,) u8
    (the laser id)."""

    SCHEMA = "PointCloud"
    DEFAULT_FRAME = "base_link"
    points: NDArray[np.float32] = _arr("<f4", "N", 3, finite=False)  # NaN: no return (consumers drop it)
    intensity: NDArray[np.uint8] = _arr("|u1", "N")
    ring: NDArray[np.uint8] = _arr("|u1", "N")


@dataclass(frozen=True, kw_only=True, eq=False)
class Odometry(Message):
    """Wheel odometry: T_odom_base, with its (6, 6) covariance over x, y, z, roll, pitch, yaw or None."""

    SCHEMA = "Odometry"
    DEFAULT_FRAME = "odom"
    T_odom_base: Pose = _pose()
    covariance: NDArray[np.float64] | None = _arr("<f8", 6, 6, optional=True)


@dataclass(frozen=True, kw_only=True, eq=False)
class PoseStamped(Message):
    """Ground truth T_map_base at a scan's stamp (evaluation only)."""

    SCHEMA = "PoseStamped"
    DEFAULT_FRAME = "map"
    T_map_base: Pose = _pose()


@dataclass(frozen=True, kw_only=True, eq=False)
class BevImage(Message):
    """Bird's-eye-view height image centred on the robot (DESIGN §7 bev).

    image (H, W) u8: 0 empty, 1-255 the highest point's z scaled over [z_min_m, z_max_m];
    resolution_m metres per pixel; size_m the window side; n_scans superimposed;
    source_stamp_ns the newest scan in it; window_reset when older scans were dropped for an odometry
    gap or jump, reset_reason saying which (both added later with defaults: older payloads decode as
    no reset).
    """

    SCHEMA = "BevImage"
    DEFAULT_FRAME = "base_link"
    image: NDArray[np.uint8] = _arr("|u1", "H", "W")
    resolution_m: float = _scalar(float)
    size_m: float = _scalar(float)
    z_min_m: float = _scalar(float)
    z_max_m: float = _scalar(float)
    n_scans: int = _scalar(int)
    source_stamp_ns: int = _scalar(int)
    window_reset: bool = _scalar(bool, False)
    reset_reason: str = _scalar(str, "")


@dataclass(frozen=True, kw_only=True, eq=False)
class PoseSeed(Message):
    """System 1's pose distribution for one scan, in `map`.

    position (3,) m and position_cov (3, 3) m²; quaternion (4,) x, y, z, w and orientation_cov
    (3, 3) rad² over roll, pitch, yaw; world_id of the model; latency_ms from scan to seed.
    components (version 2): 1..MAX_SEED_COMPONENTS weighted Gaussians (SeedComponent), weights summing to 1,
    the top-level fields being the heaviest's. Constructed (or decoded from version 1) without components, the
    seed has one of weight 1 made of its top-level fields, so a reader can always iterate `components`.
    """

    SCHEMA = "PoseSeed"
    VERSION = 2
    OLD_VERSIONS = (1,)
    DEFAULT_FRAME = "map"
    source_stamp_ns: int = _scalar(int)
    position: NDArray[np.float64] = _arr("<f8", 3)
    position_cov: NDArray[np.float64] = _arr("<f8", 3, 3)
    quaternion: NDArray[np.float64] = _arr("<f8", 4)
    orientation_cov: NDArray[np.float64] = _arr("<f8", 3, 3)
    world_id: str = _scalar(str)
    latency_ms: float = _scalar(float, 0.0)
    components: tuple[SeedComponent, ...] = _components()

    def __post_init__(self) -> None:
        super().__post_init__()
        norm = float(np.linalg.norm(self.quaternion))
        if not math.isfinite(norm) or abs(norm - 1.0) > 1e-3:
            raise ValueError(f"PoseSeed.quaternion: expected a unit quaternion, found norm {norm:.6g}")
        for name in ("position", "position_cov", "orientation_cov"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"PoseSeed.{name}: expected finite values")
        if not self.components:
            object.__setattr__(self, "components", (SeedComponent(
                1.0, self.position, self.position_cov, self.quaternion, self.orientation_cov),))
            return
        # the top-level fields are the heaviest component's (readers of version 1 see its best guess)
        top = max(c.weight for c in self.components)
        heaviest = [i for i, c in enumerate(self.components) if c.weight == top]
        for name in COMPONENT_ARRAYS:
            if not any(np.array_equal(getattr(self, name), getattr(self.components[i], name)) for i in heaviest):
                i = heaviest[0]
                raise ValueError(f"PoseSeed.components[{i}].{name}: the top-level {name} must equal the heaviest "
                                 f"component's (weight {top:.6g}), found {getattr(self, name).tolist()} "
                                 f"against {getattr(self.components[i], name).tolist()}")

    @classmethod
    def from_components(cls, *, stamp_ns: int, source_stamp_ns: int, components: Sequence[SeedComponent],
                        world_id: str, latency_ms: float = 0.0, seq: int = 0, frame_id: str = "") -> PoseSeed:
        """A seed of `components` sorted by weight (descending, stable), weights normalised to sum 1, the
        top-level fields set from the heaviest. ValueError on no components or more than MAX_SEED_COMPONENTS."""
        if not components:
            raise ValueError("PoseSeed.components: expected at least one component, found none")
        total = math.fsum(c.weight for c in components)
        ordered = tuple(dataclasses.replace(c, weight=c.weight / total)
                        for c in sorted(components, key=lambda c: -c.weight))
        best = ordered[0]
        return cls(stamp_ns=stamp_ns, seq=seq, frame_id=frame_id, source_stamp_ns=source_stamp_ns,
                   position=best.position, position_cov=best.position_cov, quaternion=best.quaternion,
                   orientation_cov=best.orientation_cov, world_id=world_id, latency_ms=latency_ms,
                   components=ordered)


@dataclass(frozen=True, kw_only=True, eq=False)
class PoseEstimate(Message):
    """System 2's estimate for one scan: T_map_base with covariance (6, 6) over x, y, z, roll, pitch,
    yaw; status one of STATUS_VALUES; n_particles, n_eff; update_ms of compute.

    T_map_base and covariance are None exactly while `initialising` (no particles yet: there is no
    estimate, and none is invented); the message is still sent, so lockstep replay can go on."""

    SCHEMA = "PoseEstimate"
    DEFAULT_FRAME = "map"
    source_stamp_ns: int = _scalar(int)
    T_map_base: Pose | None = _pose(optional=True)
    covariance: NDArray[np.float64] | None = _arr("<f8", 6, 6, optional=True)
    status: str = _scalar(str, choices=STATUS_VALUES)
    n_particles: int = _scalar(int)
    n_eff: float = _scalar(float)
    update_ms: float = _scalar(float)

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.T_map_base is None) != (self.status == "initialising") or \
                (self.covariance is None) != (self.T_map_base is None):
            raise ValueError(f"PoseEstimate.T_map_base: a pose and covariance exactly when status is not "
                             f"initialising, found status {self.status!r} with pose "
                             f"{'None' if self.T_map_base is None else 'set'}")


@dataclass(frozen=True, kw_only=True, eq=False)
class ParticleSet(Message):
    """Decimated particles for viewing: poses (M, 7) f4 as x, y, z, qx, qy, qz, qw; weights (M,) f4."""

    SCHEMA = "ParticleSet"
    DEFAULT_FRAME = "map"
    source_stamp_ns: int = _scalar(int)
    poses: NDArray[np.float32] = _arr("<f4", "M", 7)
    weights: NDArray[np.float32] = _arr("<f4", "M")


@dataclass(frozen=True, kw_only=True, eq=False)
class Transform(Message):
    """T_map_odom (frame_id `map`, child `odom`), so consumers get map poses at odometry rate."""

    SCHEMA = "Transform"
    DEFAULT_FRAME = "map"
    child_frame_id: str = _scalar(str, "odom")
    T_map_odom: Pose = _pose()


@dataclass(frozen=True, kw_only=True, eq=False)
class ReplayStatus(Message):
    """Replayer progress. source `nclt`, `mcap` or `bag`; session (date or file); progress 0..1;
    sensor_stamp_ns the newest published stamp; rate (None = as fast as possible); state
    `playing`/`finished`; events: maps such as {"type": "kidnap", "from_stamp_ns": .., "to_stamp_ns": ..}
    (evaluation only)."""

    SCHEMA = "ReplayStatus"
    DEFAULT_FRAME = ""
    source: str = _scalar(str, choices=("nclt", "mcap", "bag"))
    session: str = _scalar(str)
    progress: float = _scalar(float)
    sensor_stamp_ns: int = _scalar(int)
    rate: float | None = _scalar(float, None, optional=True)
    state: str = _scalar(str, "playing", choices=("playing", "finished"))
    messages_published: int = _scalar(int, 0)
    events: tuple[dict[str, Any], ...] = _events()


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.SCHEMA: cls
    for cls in (PointCloud, Odometry, PoseStamped, BevImage, PoseSeed, PoseEstimate, ParticleSet,
                Transform, ReplayStatus)
}


def decode_message(payload: bytes | bytearray | memoryview) -> Message:
    """Decode any hyloc message by its header's schema; DecodeError for unknown schemas."""
    obj = unpack_payload(payload)
    header = _check_header(obj, "message")
    cls = MESSAGE_TYPES.get(header["schema"])
    if cls is None:
        raise DecodeError(f"message.schema: expected one of {sorted(MESSAGE_TYPES)}, found {header['schema']!r}")
    return cls.from_wire(obj)


def parse_encoding(encoding: str) -> tuple[str, int] | None:
    """`application/msgpack;PoseSeed/2` -> ("PoseSeed", 2); None for any other encoding."""
    prefix = "application/msgpack;"
    if not encoding.startswith(prefix):
        return None
    schema, _, version = encoding[len(prefix):].rpartition("/")
    if not schema or not version.isdigit():
        return None
    return schema, int(version)


def _nullable(schema: dict[str, Any], optional: bool) -> dict[str, Any]:
    return {"anyOf": [schema, {"type": "null"}]} if optional else schema


def _array_schema(spec: ArraySpec) -> dict[str, Any]:
    dims = [{"type": "integer", "const": d} if isinstance(d, int) else {"type": "integer", "minimum": 0}
            for d in spec.shape]
    return _nullable({
        "type": "object", "description": f"array {spec.dtype} shape {list(spec.shape)}",
        "required": ["dtype", "shape", "data"],
        "properties": {"dtype": {"const": np.dtype(spec.dtype).str},
                       "shape": {"type": "array", "prefixItems": dims, "minItems": len(dims), "maxItems": len(dims)},
                       "data": {"type": "string", "contentMediaType": "application/octet-stream"}}},
        spec.optional)


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """A JSON Schema (draft 2020-12) of the message as unpacked from msgpack (stored in MCAP schema records).

    Array `data` is msgpack bin: JSON has no bytes type, so it is declared a string with
    contentMediaType application/octet-stream (validators are told to take bytes for it). Optional
    fields accept null, as they are sent. Unknown keys are allowed (decoders ignore them: forward
    compatibility)."""
    versions = cls.decodable_versions()
    props: dict[str, Any] = {
        "schema": {"type": "string", "const": cls.SCHEMA},
        "version": {"type": "integer", "const": cls.VERSION} if len(versions) == 1 else
        {"type": "integer", "enum": list(versions)},
        "stamp_ns": {"type": "integer"}, "seq": {"type": "integer"}, "frame_id": {"type": "string"},
    }
    conditions: list[dict[str, Any]] = []
    for f in cls._body_fields():
        spec = f.metadata["spec"]
        if isinstance(spec, ArraySpec):
            props[f.name] = _array_schema(spec)
        elif isinstance(spec, PoseSpec):
            props[f.name] = _nullable({"type": "object", "required": ["position", "orientation"], "properties": {
                "position": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                "orientation": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
                                "description": "quaternion x, y, z, w"}}}, spec.optional)
        elif isinstance(spec, EventsSpec):
            props[f.name] = {"type": "array", "items": {"type": "object"}}
        elif isinstance(spec, ComponentsSpec):
            props[f.name] = {
                "type": "array", "minItems": 1, "maxItems": spec.max_items,
                "description": f"weighted components (version >= {spec.since}), weights summing to 1",
                "items": {"type": "object", "required": list(COMPONENT_KEYS), "properties": {
                    "weight": {"type": "number", "exclusiveMinimum": 0},
                    **{k: _array_schema(a) for k, a in COMPONENT_ARRAYS.items()}}}}
            # required from the version that introduced it on (an older payload has none)
            conditions.append({"if": {"properties": {"version": {"minimum": spec.since}}},
                               "then": {"required": [f.name]}})
        else:
            t = {int: "integer", float: "number", str: "string", bool: "boolean"}[spec.kind]
            scalar: dict[str, Any] = {"type": t}
            if spec.choices:
                scalar["enum"] = list(spec.choices)
            props[f.name] = _nullable(scalar, spec.optional)
    doc: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"hyloc.{cls.SCHEMA}",
        "description": (cls.__doc__ or "").strip(), "type": "object", "properties": props,
        "required": [*HEADER_KEYS, *(f.name for f in cls._body_fields()
                                     if not _may_be_missing(f) and not isinstance(f.metadata["spec"], ComponentsSpec))]}
    if conditions:
        doc["allOf"] = conditions
    return doc


def _may_be_missing(f: dataclasses.Field[Any]) -> bool:
    """A scalar or event field with a default may be missing on the wire (an older publisher): the decoder
    fills in the default."""
    return isinstance(f.metadata["spec"], ScalarSpec | EventsSpec) and f.default is not dataclasses.MISSING
