"""One-line summaries of hyloc payloads for people watching the bus (zenoh-cli's `--decoder hyloc`).

`summarize(key, payload)` decodes the payload as the message its key carries (common/key_decode),
by its header's schema on any other key, or as a service's self-description on `hyloc/@info/...`, and
renders one line: the key, `Schema/version` (the payload's: a version-1 seed says /1), `#seq`, `t=<s>.<ns>`
(the exact integer stamp), `[frame]`, then the fields separated by ` | `. Arrays show shape, dtype and
[min, max] (a scan is never printed point by point), poses `xyz (x, y, z) m yaw Y°`, covariances the standard
deviations of their diagonal, stamps inside a message their offset from the header's, a multimodal seed
`K components w …` (its heaviest weights, and how far its means spread from the heaviest's; nothing for one
component). A payload that does not decode gives one line saying so, never a
traceback. Pure: no Zenoh, no files, no clock.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import topics
from common.errors import DecodeError, HylocError
from common.geometry import Pose, matrix_to_euler, quat_to_matrix
from common.key_decode import decode_on_key
from common.messages import Message, SeedComponent, peek_header, unpack_payload

SEP = " | "
#: weights shown of a multimodal seed (the rest as …)
TOP_WEIGHTS = 3
#: the longest rendering of one @info value (a service's description is small; garbage must not flood a terminal)
MAX_VALUE_CHARS = 160


# ---------------------------------------------------------------- values
def stamp(ns: int) -> str:
    """Integer nanoseconds -> `t=<seconds>.<9 digits>` (exact: no float rounding of a 19-digit stamp)."""
    sign = "-" if ns < 0 else ""
    s, frac = divmod(abs(int(ns)), 1_000_000_000)
    return f"t={sign}{s}.{frac:09d}"


def num(v: float | int) -> str:
    return str(int(v)) if isinstance(v, int | np.integer) else f"{float(v):.4g}"


def vec(values: NDArray[Any] | list[float], fmt: str = ".3f") -> str:
    return "(" + ", ".join(format(float(v), fmt) for v in values) + ")"


def array_summary(a: NDArray[Any]) -> str:
    """`(N, 3) <f4 [min, max]`; non-finite entries are counted, not folded into the range."""
    head = f"{tuple(a.shape)} {a.dtype.str}"
    if a.size == 0:
        return f"{head} empty"
    if a.dtype.kind == "f":
        finite = np.isfinite(a)
        n_bad = int(a.size - np.count_nonzero(finite))
        if n_bad == a.size:
            return f"{head} all {n_bad} non-finite"
        vals = a if n_bad == 0 else a[finite]
        rng = f"[{num(vals.min())}, {num(vals.max())}]"
        return f"{head} {rng}" + (f" ({n_bad} non-finite)" if n_bad else "")
    return f"{head} [{num(int(a.min()))}, {num(int(a.max()))}]"


def yaw_deg(quaternion: NDArray[Any]) -> float:
    """Heading (rotation about z, REP-103) in degrees of a quaternion (x, y, z, w)."""
    return math.degrees(float(matrix_to_euler(quat_to_matrix(np.asarray(quaternion, float)))[2]))


def pose_summary(p: Pose) -> str:
    return f"xyz {vec(p.position)} m yaw {yaw_deg(p.quaternion):.2f}°"


def covariance_summary(name: str, c: NDArray[Any]) -> str:
    """Standard deviations of the diagonal: a (6, 6) pose covariance over x, y, z (m), roll, pitch, yaw
    (shown in °); a (3, 3) one in m, or in ° when it is over orientations."""
    with np.errstate(invalid="ignore"):  # a negative variance shows as nan: it is the message's, not ours
        sd = np.sqrt(np.diagonal(c).astype(np.float64))
    if c.shape == (6, 6):
        return f"σ xyz {vec(sd[:3], '.4g')} m rpy {vec(np.degrees(sd[3:]), '.3g')}°"
    if c.shape == (3, 3) and "orientation" in name:
        return f"σ rpy {vec(np.degrees(sd), '.3g')}°"
    if c.shape == (3, 3):
        return f"σ xyz {vec(sd, '.4g')} m"
    return array_summary(c)


def field_summary(name: str, value: Any, stamp_ns: int) -> str | None:
    """`name rendering` of one message field; None for a field not worth a column (False, empty text)."""
    if value is None:
        return f"{name} none"
    if isinstance(value, Pose):
        return f"{name} {pose_summary(value)}"
    if isinstance(value, np.ndarray):
        if name == "covariance" or name.endswith("_cov"):
            return f"{name} {covariance_summary(name, value)}"
        if name == "position" and value.shape == (3,):
            return f"{name} {vec(value)} m"
        if name == "quaternion" and value.shape == (4,):
            return f"yaw {yaw_deg(value):.2f}°"
        return f"{name} {array_summary(value)}"
    if isinstance(value, bool):
        return name if value else None
    if isinstance(value, int) and name.endswith("stamp_ns"):
        d = value - stamp_ns
        return f"{name} = t" if d == 0 else f"{name} t{d / 1e6:+.3f} ms"
    if isinstance(value, int | float):
        return f"{name} {num(value)}"
    if isinstance(value, str):
        return f"{name} {value}" if value else None
    if isinstance(value, tuple) and value and isinstance(value[0], SeedComponent):
        return components_summary(value)
    if isinstance(value, tuple):  # events: a list of small maps, shown by their type
        kinds = ", ".join(str(e.get("type", "?")) for e in value)
        return f"{name} {len(value)}" + (f" ({kinds})" if value else "")
    return f"{name} {clip(repr(value))}"


def components_summary(comps: tuple[SeedComponent, ...]) -> str | None:
    """`3 components w 0.5, 0.3, 0.2 within 21.4 m` (the heaviest weights; the farthest component mean from the
    heaviest's); None for one component (a unimodal seed: its top-level fields say it all)."""
    if len(comps) <= 1:
        return None
    w = np.array([c.weight for c in comps])
    order = np.argsort(-w, kind="stable")
    shown = ", ".join(f"{w[i]:.3g}" for i in order[:TOP_WEIGHTS]) + (", …" if len(comps) > TOP_WEIGHTS else "")
    means = np.stack([c.position for c in comps])
    spread = float(np.max(np.linalg.norm(means - means[order[0]], axis=1)))
    return f"{len(comps)} components w {shown} within {spread:.1f} m"


def clip(text: str, limit: int = MAX_VALUE_CHARS) -> str:
    text = " ".join(text.split())  # one line, whatever the payload held
    return text if len(text) <= limit else text[: limit - 1] + "…"


# ---------------------------------------------------------------- messages
def summarize_message(msg: Message, version: int | None = None) -> str:
    """`Schema/version #seq t=… [frame] | field | field …` (without the key); version: the payload's (default the
    type's current one)."""
    v = msg.VERSION if version is None else version
    head = f"{msg.SCHEMA}/{v} #{msg.seq} {stamp(msg.stamp_ns)}" + (f" [{msg.frame_id}]" if msg.frame_id else "")
    parts = [field_summary(f.name, getattr(msg, f.name), msg.stamp_ns) for f in dataclasses.fields(msg)
             if f.name not in ("stamp_ns", "seq", "frame_id")]
    return SEP.join([head, *(p for p in parts if p is not None)])


def info_value(name: str, value: Any) -> str:
    if isinstance(value, list):
        return ", ".join(clip(str(v)) for v in value) or "none"
    if isinstance(value, Mapping):
        return clip(", ".join(f"{k} {v}" for k, v in value.items()) or "none")
    if isinstance(value, int) and not isinstance(value, bool) and name.endswith("_ns"):
        return stamp(value)
    return clip(str(value))


def summarize_info(obj: Any, key: str = "@info") -> str:
    """A service's self-description (common/bus.py `Bus.info`: service, robot, pid, started_ns, zid,
    publishes, subscribes, counters) as `info | service bev | … | counters in 12, out 3, …`."""
    if not isinstance(obj, Mapping) or not obj:
        raise DecodeError(f"{key}: expected a msgpack map of a service's description, found "
                          f"{type(obj).__name__}")
    return SEP.join(["info", *(f"{k} {info_value(str(k), v)}" for k, v in obj.items())])


def is_info_key(key: str) -> bool:
    parts = key.split("/")
    return len(parts) >= 2 and parts[0] == topics.ROOT and parts[1] == "@info"


def summarize(key: str, payload: bytes | bytearray | memoryview) -> str:
    """The one-line summary of a payload seen on `key`; a line starting `<key> hyloc: cannot decode` if it does
    not decode as what the key carries."""
    data = bytes(payload)
    try:
        if is_info_key(key):
            body = summarize_info(unpack_payload(data, key), key)
        else:
            msg = decode_on_key(key, data)
            body = summarize_message(msg, peek_header(data)["version"])  # the header only: cheap on a scan
    except HylocError as e:  # DecodeError: garbage, another schema or version, a bad field
        return f"{key} hyloc: cannot decode {len(data)} bytes: {clip(str(e), 400)}"
    return f"{key} {body}"
