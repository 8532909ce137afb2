"""Wire format of every bus message (DESIGN §4): golden bytes, field-by-field decoding, round trips,
and DecodeError (naming the field) on every kind of bad payload.

The golden files under tests/fixtures/golden/ are the truth: a change of the encoding that alters
them is a wire-format change (bump the schema version). Regenerate them only on purpose:

    HYLOC_REGEN_GOLDEN=1 .venv/bin/pytest tests/test_messages.py

`pose_seed_v1.msgpack` is PoseSeed version 1 as the code before version 2 wrote it (the former
PoseSeed.msgpack, kept byte for byte): it is never regenerated, and must keep decoding (as one component).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jsonschema
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import DecodeError
from common.geometry import Pose
from common.messages import (
    HEADER_KEYS,
    MAX_SEED_COMPONENTS,
    MESSAGE_TYPES,
    STATUS_VALUES,
    BevImage,
    Message,
    Odometry,
    ParticleSet,
    PointCloud,
    PoseEstimate,
    PoseSeed,
    PoseStamped,
    ReplayStatus,
    SeedComponent,
    Transform,
    decode_message,
    json_schema,
    parse_encoding,
    peek_header,
)

GOLDEN = Path(__file__).parent / "fixtures" / "golden"
REGEN = os.environ.get("HYLOC_REGEN_GOLDEN") == "1"
STAMP = 1_326_030_975_726_043_000  # an NCLT-era stamp in ns (needs 64 bits)

# A pose with a non-trivial rotation whose quaternion is exact in binary: 90° about z.
_Q90Z = np.array([0.0, 0.0, 2**-0.5, 2**-0.5])
POSE_A = Pose(np.array([1.5, -2.25, 0.125]), _Q90Z)
POSE_B = Pose(np.array([100.0, 200.5, -3.0]), np.array([0.0, 0.0, 0.0, 1.0]))


def _cov6() -> np.ndarray:
    return np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003]) + 0.0005 * (np.ones((6, 6)) - np.eye(6))


def pose_seed_v1() -> PoseSeed:
    """The seed of the version-1 golden file (tests/fixtures/golden/pose_seed_v1.msgpack): no components."""
    return PoseSeed(stamp_ns=STAMP + 40_000_000, seq=11, source_stamp_ns=STAMP, position=np.array([1.0, 2.0, 3.0]),
                    position_cov=np.diag([4.0, 5.0, 6.0]), quaternion=_Q90Z.copy(),
                    orientation_cov=np.diag([0.0225, 0.0225, 0.25]), world_id="sim-tiny-0123abcd", latency_ms=12.5)


def seed_components(weights: list[float]) -> list[SeedComponent]:
    """One component per weight, the first being pose_seed_v1's fields, the others 10 m apart along x with yaws
    of their own."""
    v1 = pose_seed_v1()
    out = [SeedComponent(weights[0], v1.position, v1.position_cov, v1.quaternion, v1.orientation_cov)]
    for i in range(1, len(weights)):
        yaw = 0.5 * i
        q = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
        out.append(SeedComponent(weights[i], v1.position + [10.0 * i, 0.0, 0.0], np.diag([1.0 + i, 2.0, 0.5]), q,
                                 np.diag([0.01, 0.01, 0.1 * i])))
    return out


def multimodal_seed(weights: list[float], stamp_ns: int = STAMP + 40_000_000, seq: int = 11) -> PoseSeed:
    """A version-2 seed of seed_components(weights) (exact binary weights keep the golden bytes literal)."""
    return PoseSeed.from_components(stamp_ns=stamp_ns, seq=seq, source_stamp_ns=STAMP,
                                    components=seed_components(weights), world_id="sim-tiny-0123abcd",
                                    latency_ms=12.5)


def golden_messages() -> dict[str, Message]:
    """One message of every type, from fixed values (no randomness, small arrays)."""
    n = 4
    points = np.arange(n * 3, dtype=np.float32).reshape(n, 3) * np.float32(0.5) - np.float32(1.0)
    msgs: list[Message] = [
        PointCloud(stamp_ns=STAMP, seq=7, points=points, intensity=np.array([0, 1, 128, 255], np.uint8),
                   ring=np.array([0, 5, 16, 31], np.uint8)),
        Odometry(stamp_ns=STAMP + 10_000_000, seq=8, T_odom_base=POSE_A, covariance=_cov6()),
        PoseStamped(stamp_ns=STAMP + 20_000_000, seq=9, T_map_base=POSE_B),
        BevImage(stamp_ns=STAMP + 30_000_000, seq=10, image=np.arange(12, dtype=np.uint8).reshape(3, 4) * 20,
                 resolution_m=0.25, size_m=100.0, z_min_m=-2.0, z_max_m=8.0, n_scans=10,
                 source_stamp_ns=STAMP),
        multimodal_seed([0.75, 0.25]),  # version 2: two components
        PoseEstimate(stamp_ns=STAMP + 50_000_000, seq=12, source_stamp_ns=STAMP, T_map_base=POSE_A,
                     covariance=_cov6(), status="localised", n_particles=1000, n_eff=321.5, update_ms=45.25),
        ParticleSet(stamp_ns=STAMP + 60_000_000, seq=13, source_stamp_ns=STAMP,
                    poses=np.array([[0, 0, 0, 0, 0, 0, 1], [1, 2, 3, 0, 0, 1, 0]], np.float32),
                    weights=np.array([0.25, 0.75], np.float32)),
        Transform(stamp_ns=STAMP + 70_000_000, seq=14, T_map_odom=POSE_B),
        ReplayStatus(stamp_ns=STAMP + 80_000_000, seq=15, source="nclt", session="2012-02-12", progress=0.5,
                     sensor_stamp_ns=STAMP + 80_000_000, rate=2.0, state="playing", messages_published=1234,
                     events=({"type": "kidnap", "from_stamp_ns": STAMP, "to_stamp_ns": STAMP + 10**9},)),
    ]
    return {m.SCHEMA: m for m in msgs}


def variant_messages() -> list[Message]:
    """The optional and defaulted forms: covariance None, rate None, no events, a finished replay; seeds of one
    (no components given) and three components."""
    return [
        Odometry(stamp_ns=1, T_odom_base=POSE_B, covariance=None),
        ReplayStatus(stamp_ns=2, source="mcap", session="run.mcap", progress=1.0, sensor_stamp_ns=2, rate=None,
                     state="finished"),
        ReplayStatus(stamp_ns=3, source="mcap", session="x", progress=0.0, sensor_stamp_ns=3, rate=None,
                     events=({"type": "kidnap", "from_stamp_ns": 1, "to_stamp_ns": 2},
                             {"type": "note", "text": "second", "ok": True, "x": 1.5})),
        PointCloud(stamp_ns=0, points=np.zeros((0, 3), np.float32), intensity=np.zeros(0, np.uint8),
                   ring=np.zeros(0, np.uint8)),
        ParticleSet(stamp_ns=4, source_stamp_ns=4, poses=np.zeros((0, 7), np.float32),
                    weights=np.zeros(0, np.float32)),
        PoseEstimate(stamp_ns=5, source_stamp_ns=5, T_map_base=POSE_B, covariance=np.eye(6), status="lost",
                     n_particles=0, n_eff=0.0, update_ms=0.0, frame_id="other_map"),
        PoseEstimate(stamp_ns=6, source_stamp_ns=6, T_map_base=None, covariance=None, status="initialising",
                     n_particles=0, n_eff=0.0, update_ms=0.1),
        pose_seed_v1(),
        multimodal_seed([0.5, 0.25, 0.25], stamp_ns=7, seq=3),
    ]


def regenerate_golden() -> None:
    """Write the golden files (only with HYLOC_REGEN_GOLDEN=1; the committed files are the truth)."""
    GOLDEN.mkdir(parents=True, exist_ok=True)
    for name, msg in golden_messages().items():
        (GOLDEN / f"{name}.msgpack").write_bytes(msg.encode())


if REGEN:
    regenerate_golden()


def assert_same_message(got: Message, want: Message) -> None:
    """Every dataclass field equal: header, arrays (dtype, shape, bytes), poses, scalars, events."""
    assert type(got) is type(want)
    for f in dataclasses.fields(want):
        g, w = getattr(got, f.name), getattr(want, f.name)
        where = f"{want.SCHEMA}.{f.name}"
        if isinstance(w, np.ndarray):
            assert isinstance(g, np.ndarray), where
            assert g.dtype == w.dtype and g.shape == w.shape, (where, g.dtype, g.shape)
            assert g.tobytes() == w.tobytes(), where
        elif isinstance(w, tuple) and w and isinstance(w[0], SeedComponent):
            assert isinstance(g, tuple) and len(g) == len(w), where
            for i, (gc, wc) in enumerate(zip(g, w, strict=True)):
                assert type(gc.weight) is float and gc.weight == wc.weight, (f"{where}[{i}].weight", gc.weight)
                for k in ("position", "position_cov", "quaternion", "orientation_cov"):
                    ga, wa = getattr(gc, k), getattr(wc, k)
                    assert ga.dtype == wa.dtype and ga.shape == wa.shape and ga.tobytes() == wa.tobytes(), \
                        f"{where}[{i}].{k}"
        elif isinstance(w, Pose):
            assert isinstance(g, Pose), where
            assert g.position.tobytes() == w.position.tobytes(), where
            assert g.quaternion.tobytes() == w.quaternion.tobytes(), where
        else:
            assert g == w and type(g) is type(w), (where, g, w)


def _wire(msg: Message) -> dict[str, Any]:
    return msgpack.unpackb(msg.encode(), raw=False)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# ---------------------------------------------------------------- golden bytes
def test_every_message_type_has_a_golden_message() -> None:
    assert set(golden_messages()) == set(MESSAGE_TYPES)
    for name, cls in MESSAGE_TYPES.items():
        assert name == cls.SCHEMA


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_encode_matches_golden_bytes(name: str) -> None:
    path = GOLDEN / f"{name}.msgpack"
    assert path.is_file(), f"{path} missing: run HYLOC_REGEN_GOLDEN=1 pytest tests/test_messages.py once"
    golden = path.read_bytes()
    assert len(golden) < 2048
    assert golden_messages()[name].encode() == golden


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_golden_bytes_decode_to_every_field(name: str) -> None:
    golden = (GOLDEN / f"{name}.msgpack").read_bytes()
    want = golden_messages()[name]
    cls = MESSAGE_TYPES[name]
    for got in (cls.decode(golden), decode_message(golden), decode_message(memoryview(golden)),
                cls.decode(bytearray(golden))):
        assert_same_message(got, want)
    # The header comes first, in the documented order, and mirrors the Zenoh encoding.
    wire = msgpack.unpackb(golden, raw=False)
    assert tuple(wire)[:5] == HEADER_KEYS
    assert wire["schema"] == name and wire["version"] == cls.VERSION
    assert parse_encoding(cls.encoding()) == (name, cls.VERSION)
    assert cls.encoding() == f"application/msgpack;{name}/{cls.VERSION}"
    head = peek_header(golden)
    assert {k: head[k] for k in HEADER_KEYS} == {k: wire[k] for k in HEADER_KEYS}


def test_golden_point_cloud_fields_by_hand() -> None:
    """One type checked against literal values, independently of the message constructors."""
    pc = PointCloud.decode((GOLDEN / "PointCloud.msgpack").read_bytes())
    assert (pc.stamp_ns, pc.seq, pc.frame_id) == (STAMP, 7, "base_link")
    assert pc.points.dtype == np.dtype("<f4") and pc.points.shape == (4, 3)
    np.testing.assert_array_equal(pc.points[0], [-1.0, -0.5, 0.0])
    np.testing.assert_array_equal(pc.points[3], [3.5, 4.0, 4.5])
    np.testing.assert_array_equal(pc.intensity, [0, 1, 128, 255])
    np.testing.assert_array_equal(pc.ring, [0, 5, 16, 31])
    # zero-copy: decoded arrays are read-only views of the payload
    assert not pc.points.flags.writeable
    wire = msgpack.unpackb((GOLDEN / "PointCloud.msgpack").read_bytes(), raw=False)
    assert wire["points"] == {"dtype": "<f4", "shape": [4, 3], "data": pc.points.tobytes()}
    assert wire["intensity"]["dtype"] == "|u1"
    rs = ReplayStatus.decode((GOLDEN / "ReplayStatus.msgpack").read_bytes())
    assert rs.events == ({"type": "kidnap", "from_stamp_ns": STAMP, "to_stamp_ns": STAMP + 10**9},)
    assert rs.rate == 2.0 and rs.frame_id == ""
    ps = PoseSeed.decode((GOLDEN / "PoseSeed.msgpack").read_bytes())
    assert ps.world_id == "sim-tiny-0123abcd" and ps.latency_ms == 12.5 and ps.frame_id == "map"
    np.testing.assert_array_equal(ps.orientation_cov, np.diag([0.0225, 0.0225, 0.25]))


def test_pose_seed_v1_golden_still_decodes_as_one_component() -> None:
    """A version-1 seed (recorded before version 2) decodes; its one component of weight 1 is its fields."""
    old = (GOLDEN / "pose_seed_v1.msgpack").read_bytes()
    wire = msgpack.unpackb(old, raw=False)
    assert wire["version"] == 1 and "components" not in wire
    want = pose_seed_v1()
    for got in (PoseSeed.decode(old), decode_message(old)):
        assert_same_message(got, want)
        assert isinstance(got, PoseSeed) and len(got.components) == 1
        c = got.components[0]
        assert c.weight == 1.0
        np.testing.assert_array_equal(c.position, [1.0, 2.0, 3.0])
        np.testing.assert_array_equal(c.position_cov, np.diag([4.0, 5.0, 6.0]))
        np.testing.assert_array_equal(c.quaternion, _Q90Z)
        np.testing.assert_array_equal(c.orientation_cov, np.diag([0.0225, 0.0225, 0.25]))
    # re-encoded it is a version-2 seed carrying that component
    again = msgpack.unpackb(PoseSeed.decode(old).encode(), raw=False)
    assert again["version"] == 2 and len(again["components"]) == 1 and again["components"][0]["weight"] == 1.0
    assert PoseSeed.encoding() == "application/msgpack;PoseSeed/2"


def test_golden_pose_seed_v2_components_by_hand() -> None:
    """The v2 golden file against literal values: two component maps, heaviest first, arrays as array maps."""
    golden = (GOLDEN / "PoseSeed.msgpack").read_bytes()
    wire = msgpack.unpackb(golden, raw=False)
    assert wire["version"] == 2 and list(wire)[-1] == "components"
    comps = wire["components"]
    assert [c["weight"] for c in comps] == [0.75, 0.25]
    for c in comps:
        assert list(c) == ["weight", "position", "position_cov", "quaternion", "orientation_cov"]
        assert c["position"]["dtype"] == "<f8" and c["position"]["shape"] == [3]
        assert c["position_cov"]["shape"] == [3, 3] and c["quaternion"]["shape"] == [4]
    np.testing.assert_array_equal(np.frombuffer(comps[1]["position"]["data"], "<f8"), [11.0, 2.0, 3.0])
    ps = PoseSeed.decode(golden)
    np.testing.assert_array_equal(ps.position, ps.components[0].position)
    np.testing.assert_array_equal(ps.components[1].position_cov, np.diag([2.0, 2.0, 0.5]))


# ---------------------------------------------------------------- round trips
ALL_SAMPLES = list(golden_messages().values()) + variant_messages()


@pytest.mark.parametrize("msg", ALL_SAMPLES, ids=lambda m: f"{m.SCHEMA}-{m.stamp_ns}")
def test_decode_encode_round_trip(msg: Message) -> None:
    payload = msg.encode()
    back = type(msg).decode(payload)
    assert_same_message(back, msg)
    assert back.encode() == payload
    assert_same_message(decode_message(payload), msg)


def test_optional_and_default_fields_round_trip() -> None:
    odo = Odometry.decode(Odometry(stamp_ns=1, T_odom_base=POSE_B, covariance=None).encode())
    assert odo.covariance is None
    rs = ReplayStatus.decode(variant_messages()[2].encode())
    assert rs.rate is None and len(rs.events) == 2 and rs.events[1]["text"] == "second"
    # defaulted fields may be absent on the wire (an older writer): the decoder fills the defaults
    wire = _wire(variant_messages()[1])
    for k in ("rate", "state", "messages_published", "events"):
        del wire[k]
    rs = ReplayStatus.decode(_pack(wire))
    assert (rs.rate, rs.state, rs.messages_published, rs.events) == (None, "playing", 0, ())
    # unknown keys are ignored (fields are added, never renamed)
    wire = _wire(golden_messages()["PoseStamped"])
    wire["added_later"] = [1, 2, 3]
    assert_same_message(PoseStamped.decode(_pack(wire)), golden_messages()["PoseStamped"])


def test_constructor_converts_and_fills_defaults() -> None:
    pc = PointCloud(stamp_ns=np.int64(5), points=[[1.0, 2.0, 3.0]], intensity=[7], ring=[1])
    assert pc.points.dtype == np.float32 and pc.intensity.dtype == np.uint8 and type(pc.stamp_ns) is int
    assert pc.frame_id == "base_link"
    assert PoseEstimate(stamp_ns=0, source_stamp_ns=0, T_map_base=POSE_A, covariance=np.eye(6),
                        status="converging", n_particles=3, n_eff=1, update_ms=2).n_eff == 1.0
    with pytest.raises(ValueError, match="stamp_ns"):
        PoseStamped(stamp_ns=-1, T_map_base=POSE_A)
    with pytest.raises(ValueError, match=r"PointCloud\.intensity"):
        PointCloud(stamp_ns=0, points=np.zeros((3, 3)), intensity=np.zeros(2), ring=np.zeros(3))
    with pytest.raises(ValueError, match=r"PoseEstimate\.status"):
        PoseEstimate(stamp_ns=0, source_stamp_ns=0, T_map_base=POSE_A, covariance=np.eye(6), status="happy",
                     n_particles=3, n_eff=1.0, update_ms=2.0)


# ---------------------------------------------------------------- PoseSeed components (version 2)
def test_from_components_sorts_normalises_and_takes_the_heaviest() -> None:
    a, b, c = seed_components([2.0, 1.0, 1.0])
    unnorm = [c, a, b]  # weights 1, 2, 1: shuffled, not normalised
    seed = PoseSeed.from_components(stamp_ns=5, source_stamp_ns=4, components=unnorm, world_id="w", latency_ms=3)
    assert [x.weight for x in seed.components] == [0.5, 0.25, 0.25]
    # stable: of the equal weights, c (given first) stays before b
    np.testing.assert_array_equal(seed.components[1].position, c.position)
    np.testing.assert_array_equal(seed.components[2].position, b.position)
    for name in ("position", "position_cov", "quaternion", "orientation_cov"):
        np.testing.assert_array_equal(getattr(seed, name), getattr(a, name))
    assert (seed.stamp_ns, seed.source_stamp_ns, seed.world_id, seed.latency_ms, seed.frame_id) == \
        (5, 4, "w", 3.0, "map")
    with pytest.raises(ValueError, match=r"PoseSeed\.components: expected at least one"):
        PoseSeed.from_components(stamp_ns=5, source_stamp_ns=4, components=[], world_id="w")


def test_a_seed_without_components_has_one_of_weight_one() -> None:
    seed = pose_seed_v1()
    assert len(seed.components) == 1 and seed.components[0].weight == 1.0
    assert seed.components[0] == SeedComponent(1.0, seed.position, seed.position_cov, seed.quaternion,
                                               seed.orientation_cov)


def _seed_kwargs(comps: list[SeedComponent]) -> dict[str, Any]:
    top = comps[0]
    return dict(stamp_ns=1, source_stamp_ns=1, position=top.position, position_cov=top.position_cov,
                quaternion=top.quaternion, orientation_cov=top.orientation_cov, world_id="w", components=comps)


def test_component_validation_names_the_component_and_field() -> None:
    comps = seed_components([0.5, 0.25, 0.25])
    # weights not summing to 1
    bad = [dataclasses.replace(comps[0], weight=0.6), *comps[1:]]
    with pytest.raises(ValueError, match=r"PoseSeed\.components\[0\.\.2\]\.weight: expected weights summing to 1"):
        PoseSeed(**_seed_kwargs(bad))
    # top level not the heaviest component's
    kw = _seed_kwargs(comps) | {"position": comps[1].position}
    with pytest.raises(ValueError, match=r"PoseSeed\.components\[0\]\.position: the top-level position must equal"):
        PoseSeed(**kw)
    # the heaviest need not be first: then the top level is it, not component 0
    swapped = [comps[1], comps[0], comps[2]]
    PoseSeed(**_seed_kwargs(swapped) | {"position": comps[0].position, "position_cov": comps[0].position_cov,
                                         "quaternion": comps[0].quaternion,
                                         "orientation_cov": comps[0].orientation_cov})
    with pytest.raises(ValueError, match=r"PoseSeed\.components\[1\]\.quaternion: the top-level"):
        PoseSeed(**_seed_kwargs(swapped) | {"position": comps[0].position, "position_cov": comps[0].position_cov})
    # too many
    many = [dataclasses.replace(comps[0], weight=1.0 / 17)] * 17
    with pytest.raises(ValueError, match=rf"PoseSeed\.components: expected 1 to {MAX_SEED_COMPONENTS} components, "
                                         r"found 17"):
        PoseSeed(**_seed_kwargs(many))
    sixteen = [dataclasses.replace(comps[0], weight=1 / 16)] * 16
    assert len(PoseSeed(**_seed_kwargs(sixteen)).components) == 16
    # a component's own fields
    with pytest.raises(ValueError, match=r"SeedComponent\.position: expected finite"):
        SeedComponent(1.0, np.array([0.0, np.nan, 0.0]), np.eye(3), _Q90Z, np.eye(3))
    for w in (0.0, -0.5, np.nan, np.inf):
        with pytest.raises(ValueError, match=r"SeedComponent\.weight: expected a finite weight > 0"):
            SeedComponent(w, np.zeros(3), np.eye(3), _Q90Z, np.eye(3))
    with pytest.raises(ValueError, match=r"SeedComponent\.quaternion: expected a unit quaternion"):
        SeedComponent(1.0, np.zeros(3), np.eye(3), np.array([0.0, 0.0, 0.0, 2.0]), np.eye(3))
    with pytest.raises(ValueError, match=r"SeedComponent\.position_cov: expected shape \(3, 3\)"):
        SeedComponent(1.0, np.zeros(3), np.eye(2), _Q90Z, np.eye(3))
    with pytest.raises(ValueError, match=r"PoseSeed\.components\[1\]: expected a SeedComponent"):
        PoseSeed(**_seed_kwargs(comps) | {"components": [comps[0], {"weight": 0.5}]})


def _seed_wire() -> dict[str, Any]:
    return _wire(multimodal_seed([0.5, 0.25, 0.25]))


def _nan_at(wire: dict[str, Any], i: int, name: str) -> None:
    a = np.frombuffer(wire["components"][i][name]["data"], "<f8").copy()
    a[0] = np.nan
    wire["components"][i][name]["data"] = a.tobytes()


@pytest.mark.parametrize(("mutate", "match"), [
    (lambda w: w["components"][1].update(weight=0.3),
     r"PoseSeed\.components\[0\.\.2\]\.weight: expected weights summing"),
    (lambda w: (w["components"][0].update(weight=0.25), w["components"][1].update(weight=0.5)),
     r"PoseSeed\.components\[1\]\.position: the top-level position must equal"),
    (lambda w: w.update(components=w["components"] * 6),
     r"PoseSeed\.components: expected a list of 1 to 16 .*found a list of 18"),
    (lambda w: w.update(components=[]), r"PoseSeed\.components: expected a list of 1 to 16 .*found a list of 0"),
    (lambda w: w.update(components={"weight": 1.0}), r"PoseSeed\.components: expected a list"),
    (lambda w: w.pop("components"), r"PoseSeed\.components: missing field"),
    (lambda w: _nan_at(w, 2, "position"), r"PoseSeed\.components\[2\]\.position: expected finite"),
    (lambda w: _nan_at(w, 1, "orientation_cov"), r"PoseSeed\.components\[1\]\.orientation_cov: expected finite"),
    (lambda w: w["components"][1].update(weight=float("nan")), r"PoseSeed\.components\[1\]\.weight: expected a finite"),
    (lambda w: w["components"][2].update(weight=-0.25), r"PoseSeed\.components\[2\]\.weight: expected a finite"),
    (lambda w: w["components"][2].update(weight="0.25"), r"PoseSeed\.components\[2\]\.weight: expected a float"),
    (lambda w: w["components"][1].pop("quaternion"), r"PoseSeed\.components\[1\]\.quaternion: missing field"),
    (lambda w: w["components"][1]["position"].update(dtype="<f4", shape=[6]),
     r"PoseSeed\.components\[1\]\.position: expected dtype <f8"),
    (lambda w: w["components"][1]["position_cov"].update(shape=[9]),
     r"PoseSeed\.components\[1\]\.position_cov: expected shape \(3, 3\)"),
    (lambda w: w["components"][1].update(quaternion={"dtype": "<f8", "shape": [4], "data": bytes(32)}),
     r"PoseSeed\.components\[1\]\.quaternion: expected a unit quaternion"),
    (lambda w: w["components"].__setitem__(1, [1, 2]), r"PoseSeed\.components\[1\]: expected a component map"),
    (lambda w: w.update(version=3), r"PoseSeed\.version: expected one of \[1, 2\], found 3"),
])
def test_bad_components_on_the_wire_name_the_component_and_field(mutate: Any, match: str) -> None:
    wire = _seed_wire()
    mutate(wire)
    with pytest.raises(DecodeError, match=match):
        PoseSeed.decode(_pack(wire))
    with pytest.raises(DecodeError, match=match):
        decode_message(_pack(wire))


def test_version_1_payload_ignores_components_and_version_2_needs_them() -> None:
    """A version-1 header means the fields of version 1: a components key there is an unknown key (ignored)."""
    wire = _seed_wire()
    wire["version"] = 1
    got = PoseSeed.decode(_pack(wire))
    assert len(got.components) == 1 and got.components[0].weight == 1.0
    np.testing.assert_array_equal(got.components[0].position, wire_position(wire))


def wire_position(wire: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(wire["position"]["data"], "<f8")


@settings(max_examples=30, deadline=None)
@given(k=st.integers(1, MAX_SEED_COMPONENTS), seed=st.integers(0, 2**32 - 1))
def test_pose_seed_components_property_round_trip(k: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    comps = []
    for _ in range(k):
        q = rng.normal(size=4)
        A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        comps.append(SeedComponent(float(rng.uniform(0.01, 1.0)), rng.normal(scale=100, size=3), A @ A.T,
                                   q / np.linalg.norm(q), 0.01 * B @ B.T))
    msg = PoseSeed.from_components(stamp_ns=int(rng.integers(0, 2**62)), source_stamp_ns=1, components=comps,
                                   world_id="w")
    assert abs(sum(c.weight for c in msg.components) - 1.0) <= 1e-12
    assert all(a.weight >= b.weight for a, b in zip(msg.components, msg.components[1:], strict=False))
    back = PoseSeed.decode(msg.encode())
    assert_same_message(back, msg)
    assert back.encode() == msg.encode()


@settings(max_examples=50, deadline=None)
@given(n=st.integers(0, 3000), seed=st.integers(0, 2**32 - 1), stamp=st.integers(0, 2**63 - 1),
       seq=st.integers(0, 2**63 - 1), frame=st.text(min_size=1, max_size=20))
def test_point_cloud_property_round_trip(n: int, seed: int, stamp: int, seq: int, frame: str) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 50, (n, 3)).astype(np.float32)
    if n:
        pts[rng.integers(0, n)] = [np.nan, np.inf, -0.0]  # non-finite floats travel bit-exact
    msg = PointCloud(stamp_ns=stamp, seq=seq, frame_id=frame, points=pts,
                     intensity=rng.integers(0, 256, n, dtype=np.uint8), ring=rng.integers(0, 32, n, dtype=np.uint8))
    payload = msg.encode()
    assert len(payload) >= 14 * n
    back = PointCloud.decode(payload)
    assert_same_message(back, msg)
    assert peek_header(payload)["seq"] == seq


# ---------------------------------------------------------------- decoding errors
def _cloud_wire(n: int = 3) -> dict[str, Any]:
    return _wire(PointCloud(stamp_ns=10, points=np.ones((n, 3), np.float32), intensity=np.zeros(n, np.uint8),
                            ring=np.zeros(n, np.uint8)))


@pytest.mark.parametrize("garbage", [b"", b"\xc1", b"\x92\x01", b"\x01\x02", b"\xff\xff\xff", b"\x81\x91\x01\x01",
                                     b"\x91" * 5000, bytes(range(256))])
def test_garbage_bytes_raise_decode_error(garbage: bytes) -> None:
    with pytest.raises(DecodeError, match="PointCloud"):
        PointCloud.decode(garbage)
    with pytest.raises(DecodeError, match="message"):
        decode_message(garbage)
    with pytest.raises(DecodeError, match="header"):
        peek_header(garbage)


@pytest.mark.parametrize("obj", [[1, 2, 3], "PointCloud", 42, None, b"\x00" * 8])
def test_non_map_payload_raises_decode_error(obj: Any) -> None:
    with pytest.raises(DecodeError, match="expected a msgpack map"):
        PointCloud.decode(_pack(obj))
    with pytest.raises(DecodeError):
        peek_header(_pack(obj))


@pytest.mark.parametrize("key", HEADER_KEYS)
def test_missing_header_field_names_it(key: str) -> None:
    wire = _cloud_wire()
    del wire[key]
    with pytest.raises(DecodeError, match=rf"\.{key}: missing header field"):
        PointCloud.decode(_pack(wire))


@pytest.mark.parametrize(("key", "value"), [("schema", b"PointCloud"), ("version", "1"), ("stamp_ns", 1.5),
                                            ("stamp_ns", -1), ("seq", True), ("frame_id", None)])
def test_wrong_header_type_names_the_field(key: str, value: Any) -> None:
    wire = _cloud_wire()
    wire[key] = value
    with pytest.raises(DecodeError, match=rf"PointCloud\.{key}: expected"):
        PointCloud.decode(_pack(wire))


def test_wrong_schema_is_rejected() -> None:
    cloud = PointCloud.decode(_pack(_cloud_wire())).encode()
    with pytest.raises(DecodeError, match=r"PoseSeed\.schema: expected 'PoseSeed', found 'PointCloud'"):
        PoseSeed.decode(cloud)
    seed = golden_messages()["PoseSeed"].encode()
    with pytest.raises(DecodeError, match=r"PointCloud\.schema"):
        PointCloud.decode(seed)


def test_wrong_version_is_rejected() -> None:
    for version in (2, 0):
        wire = _cloud_wire()
        wire["version"] = version
        with pytest.raises(DecodeError, match=rf"PointCloud\.version: expected 1, found {version}"):
            PointCloud.decode(_pack(wire))
        with pytest.raises(DecodeError, match=r"PointCloud\.version"):
            decode_message(_pack(wire))


def test_unknown_schema_in_decode_message() -> None:
    wire = _cloud_wire()
    wire["schema"] = "Spaceship"
    with pytest.raises(DecodeError, match=r"message\.schema: .*found 'Spaceship'"):
        decode_message(_pack(wire))


def test_missing_body_field_names_it() -> None:
    wire = _cloud_wire()
    del wire["ring"]
    with pytest.raises(DecodeError, match=r"PointCloud\.ring: missing field"):
        PointCloud.decode(_pack(wire))
    wire = _wire(golden_messages()["PoseSeed"])
    del wire["world_id"]
    with pytest.raises(DecodeError, match=r"PoseSeed\.world_id: missing field"):
        PoseSeed.decode(_pack(wire))
    wire = _wire(golden_messages()["Odometry"])
    del wire["covariance"]  # optional arrays must still be present (as nil) on the wire
    with pytest.raises(DecodeError, match=r"Odometry\.covariance: missing field"):
        Odometry.decode(_pack(wire))


def test_wrong_dtype_same_byte_count() -> None:
    wire = _cloud_wire()
    wire["points"]["dtype"] = "<i4"  # f4 bytes labelled i4: same size, must still be refused
    with pytest.raises(DecodeError, match=r"PointCloud\.points: expected dtype <f4, found <i4"):
        PointCloud.decode(_pack(wire))
    wire = _cloud_wire()
    wire["points"] = {"dtype": "<f8", "shape": [3, 3], "data": np.ones((3, 3)).tobytes()}
    with pytest.raises(DecodeError, match=r"PointCloud\.points: expected dtype <f4, found <f8"):
        PointCloud.decode(_pack(wire))
    wire = _cloud_wire()
    wire["points"]["dtype"] = ">f4"  # big-endian is not the wire format
    with pytest.raises(DecodeError, match=r"PointCloud\.points: expected .*found '?>f4"):
        PointCloud.decode(_pack(wire))
    wire = _cloud_wire()
    wire["intensity"]["dtype"] = "|i1"
    with pytest.raises(DecodeError, match=r"PointCloud\.intensity: expected dtype \|u1"):
        PointCloud.decode(_pack(wire))


def test_byte_count_disagreeing_with_shape() -> None:
    wire = _cloud_wire()
    wire["points"]["data"] = wire["points"]["data"][:-4]
    with pytest.raises(DecodeError, match=r"PointCloud\.points: shape \(3, 3\) of <f4 needs 36 bytes, found 32"):
        PointCloud.decode(_pack(wire))


@pytest.mark.parametrize("arr", [{"dtype": "<f4", "shape": [3, 3]}, [1.0, 2.0], "bytes",
                                 {"dtype": "nonsense", "shape": [3, 3], "data": b"\0" * 36},
                                 {"dtype": "<f4", "shape": [3, -3], "data": b""},
                                 {"dtype": "<f4", "shape": "3x3", "data": b"\0" * 36},
                                 {"dtype": "<f4", "shape": [3, 3], "data": "not bytes"},
                                 {"dtype": "<f4", "shape": [3, 3], "data": b"\0" * 36, "extra": 1}])
def test_malformed_array_map(arr: Any) -> None:
    wire = _cloud_wire()
    wire["points"] = arr
    with pytest.raises(DecodeError, match=r"PointCloud\.points"):
        PointCloud.decode(_pack(wire))


@pytest.mark.parametrize(("dtype", "nbytes"), [("O", 72), ("U", 0), ("S0", 0), ("V0", 0), ("(2,)<f4", 72),
                                               ("<f4,<i4", 72), ("M8", 72)])
def test_non_numeric_dtype_label_raises_decode_error(dtype: str, nbytes: int) -> None:
    """A payload may claim any dtype string; objects, zero-size and sub-array dtypes must be refused with
    DecodeError like every other bad payload (not escape as numpy's ValueError)."""
    wire = _cloud_wire()
    wire["points"] = {"dtype": dtype, "shape": [3, 3], "data": b"\x00" * nbytes}
    with pytest.raises(DecodeError, match=r"PointCloud\.points"):
        PointCloud.decode(_pack(wire))


def test_wrong_shape_is_rejected() -> None:
    wire = _cloud_wire()
    wire["points"] = {"dtype": "<f4", "shape": [3, 2], "data": np.ones((3, 2), np.float32).tobytes()}
    with pytest.raises(DecodeError, match=r"PointCloud\.points: expected shape \(N, 3\), found \(3, 2\)"):
        PointCloud.decode(_pack(wire))
    wire = _cloud_wire()
    wire["points"] = {"dtype": "<f4", "shape": [9], "data": np.ones(9, np.float32).tobytes()}
    with pytest.raises(DecodeError, match=r"PointCloud\.points: expected shape"):
        PointCloud.decode(_pack(wire))
    wire = _wire(golden_messages()["Odometry"])
    wire["covariance"] = {"dtype": "<f8", "shape": [3, 3], "data": np.eye(3).tobytes()}
    with pytest.raises(DecodeError, match=r"Odometry\.covariance: expected shape \(6, 6\)"):
        Odometry.decode(_pack(wire))


def test_mismatched_n_between_points_and_intensity() -> None:
    wire = _cloud_wire(3)
    wire["intensity"] = {"dtype": "|u1", "shape": [4], "data": b"\x00" * 4}
    with pytest.raises(DecodeError, match=r"PointCloud\.intensity: expected shape \(N\) with N=3"):
        PointCloud.decode(_pack(wire))
    wire = _wire(golden_messages()["ParticleSet"])
    wire["weights"] = {"dtype": "<f4", "shape": [3], "data": np.ones(3, np.float32).tobytes()}
    with pytest.raises(DecodeError, match=r"ParticleSet\.weights: .*M=2"):
        ParticleSet.decode(_pack(wire))


@pytest.mark.parametrize("pose", [
    {"position": [1.0, 2.0, 3.0], "orientation": [0.0, 0.0, 0.0, 2.0]},  # not unit
    {"position": [1.0, 2.0, 3.0], "orientation": [0.0, 0.0, 0.0, 0.0]},  # zero
    {"position": [1.0, 2.0, 3.0], "orientation": [0.0, 0.0, float("nan"), 1.0]},
    {"position": [1.0, 2.0, float("inf")], "orientation": [0.0, 0.0, 0.0, 1.0]},
    {"position": [1.0, 2.0], "orientation": [0.0, 0.0, 0.0, 1.0]},  # wrong length
    {"position": [1.0, 2.0, 3.0], "orientation": [0.0, 0.0, 1.0]},
    {"position": [1.0, 2.0, 3.0], "orientation": [0.0, 0.0, 0.0, 1.0, 0.0]},
    {"position": [1.0, "2", 3.0], "orientation": [0.0, 0.0, 0.0, 1.0]},
    {"position": [1.0, 2.0, 3.0], "orientation": [False, 0.0, 0.0, True]},
    {"position": [1.0, 2.0, 3.0]},
    [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0],
])
def test_bad_pose_is_rejected(pose: Any) -> None:
    wire = _wire(golden_messages()["PoseStamped"])
    wire["T_map_base"] = pose
    with pytest.raises(DecodeError, match=r"PoseStamped\.T_map_base"):
        PoseStamped.decode(_pack(wire))


def test_pose_with_integer_components_is_accepted() -> None:
    wire = _wire(golden_messages()["Transform"])
    wire["T_map_odom"] = {"position": [1, 2, 3], "orientation": [0, 0, 0, 1]}
    t = Transform.decode(_pack(wire))
    assert t.T_map_odom.position.dtype == np.float64
    np.testing.assert_array_equal(t.T_map_odom.position, [1.0, 2.0, 3.0])


@pytest.mark.parametrize(("schema", "key", "value"), [
    ("BevImage", "n_scans", "10"), ("BevImage", "n_scans", 10.0), ("BevImage", "n_scans", True),
    ("BevImage", "resolution_m", "0.25"), ("BevImage", "resolution_m", None),
    ("PoseSeed", "world_id", 5), ("PoseSeed", "latency_ms", False), ("PoseSeed", "source_stamp_ns", 1.0),
    ("PoseEstimate", "n_particles", 1.5), ("Transform", "child_frame_id", None),
    ("ReplayStatus", "rate", "2"), ("ReplayStatus", "rate", True), ("ReplayStatus", "progress", None),
    ("ReplayStatus", "events", [1, 2]), ("ReplayStatus", "events", "kidnap"),
])
def test_wrong_scalar_type_names_the_field(schema: str, key: str, value: Any) -> None:
    wire = _wire(golden_messages()[schema])
    wire[key] = value
    with pytest.raises(DecodeError, match=rf"{schema}\.{key}: expected"):
        MESSAGE_TYPES[schema].decode(_pack(wire))


@pytest.mark.parametrize(("schema", "key", "value"), [
    ("PoseEstimate", "status", "happy"), ("PoseEstimate", "status", "Localised"),
    ("ReplayStatus", "state", "paused"), ("ReplayStatus", "source", "rosbag"),
])
def test_invalid_status_value(schema: str, key: str, value: str) -> None:
    wire = _wire(golden_messages()[schema])
    wire[key] = value
    with pytest.raises(DecodeError, match=rf"{schema}\.{key}: expected one of .*found '{value}'"):
        MESSAGE_TYPES[schema].decode(_pack(wire))


def test_every_status_value_is_accepted() -> None:
    base = golden_messages()["PoseEstimate"]
    for status in STATUS_VALUES:
        if status == "initialising":  # no particles yet: no pose, no covariance
            msg = dataclasses.replace(base, status=status, T_map_base=None, covariance=None)
        else:
            msg = dataclasses.replace(base, status=status)
        back = PoseEstimate.decode(msg.encode())
        assert back.status == status
        assert (back.T_map_base is None) == (status == "initialising")


def test_pose_estimate_has_a_pose_exactly_when_not_initialising() -> None:
    base = golden_messages()["PoseEstimate"]
    with pytest.raises(ValueError, match="T_map_base"):
        dataclasses.replace(base, status="initialising")  # a pose while initialising would be invented
    with pytest.raises(ValueError, match="T_map_base"):
        dataclasses.replace(base, T_map_base=None, covariance=None)  # localised without a pose
    with pytest.raises(ValueError, match="T_map_base"):
        dataclasses.replace(base, covariance=None)
    wire = base.to_wire()
    wire["status"] = "initialising"
    with pytest.raises(DecodeError, match="T_map_base"):
        PoseEstimate.decode(msgpack.packb(wire, use_bin_type=True))


def test_peek_header_reads_only_the_header() -> None:
    msg = golden_messages()["PointCloud"]
    payload = msg.encode()
    head = peek_header(payload)
    assert head == {"schema": "PointCloud", "version": 1, "stamp_ns": STAMP, "seq": 7, "frame_id": "base_link"}
    # the body is never touched: a payload whose body is cut off still has a readable header
    assert peek_header(payload[:80])["stamp_ns"] == STAMP
    with pytest.raises(DecodeError):
        PointCloud.decode(payload[:80])
    # a map whose first keys are not the header is refused
    with pytest.raises(DecodeError, match="missing header field"):
        peek_header(_pack({"points": 1, "schema": "PointCloud", "version": 1, "stamp_ns": 1, "seq": 0,
                           "frame_id": ""}))


# ---------------------------------------------------------------- encodings and schemas
@pytest.mark.parametrize(("encoding", "expected"), [
    ("application/msgpack;PoseSeed/1", ("PoseSeed", 1)),
    ("application/msgpack;PointCloud/12", ("PointCloud", 12)),
    ("application/msgpack;PoseSeed", None),
    ("application/msgpack;PoseSeed/x", None),
    ("application/msgpack;PoseSeed/-1", None),
    ("application/msgpack;/1", None),
    ("application/msgpack", None),
    ("application/json;PoseSeed/1", None),
    ("text/plain", None),
    ("", None),
])
def test_parse_encoding(encoding: str, expected: tuple[str, int] | None) -> None:
    assert parse_encoding(encoding) == expected


def _schema_validator(cls: type[Message]) -> jsonschema.protocols.Validator:
    """A draft 2020-12 validator of cls's JSON schema for msgpack-unpacked payloads: msgpack bin (bytes) counts
    as a string, as the schema's contentMediaType says (JSON itself has no bytes)."""
    base = jsonschema.Draft202012Validator
    checker = base.TYPE_CHECKER.redefine(
        "string", lambda _checker, v: isinstance(v, str | bytes))
    validator_cls = jsonschema.validators.extend(base, type_checker=checker)
    doc = json_schema(cls)
    base.check_schema(doc)  # the schema itself is valid draft 2020-12
    return validator_cls(doc)


@pytest.mark.parametrize("msg", ALL_SAMPLES, ids=lambda m: f"{m.SCHEMA}-{m.stamp_ns}")
def test_encoded_messages_validate_against_their_json_schema(msg: Message) -> None:
    """Real encoded messages, optional fields sent as null included (PoseEstimate while initialising,
    Odometry without covariance), are valid instances of the schema the recorder stores."""
    doc = json_schema(type(msg))
    assert json.loads(json.dumps(doc)) == doc
    errors = sorted(_schema_validator(type(msg)).iter_errors(_wire(msg)), key=str)
    assert not errors, [f"{list(e.absolute_path)}: {e.message}" for e in errors]


def test_json_schema_covers_the_null_optional_arrays() -> None:
    nulls = [m for m in ALL_SAMPLES if isinstance(m, PoseEstimate | Odometry) and m.covariance is None]
    assert {type(m) for m in nulls} == {PoseEstimate, Odometry}  # the samples do send them as null


@pytest.mark.parametrize(("schema", "mutate"), [
    ("PointCloud", lambda w: w["points"].update(dtype="<f8")),
    ("PointCloud", lambda w: w["points"].update(shape=[5])),
    ("PointCloud", lambda w: w.pop("ring")),
    ("PoseSeed", lambda w: w.update(position=None)),
    ("PoseEstimate", lambda w: w.update(status="confused")),
    ("PoseStamped", lambda w: w["T_map_base"].update(position=[0.0, 1.0])),
    ("Odometry", lambda w: w.update(schema="PoseSeed")),
    ("ReplayStatus", lambda w: w.update(state="paused")),
    ("ReplayStatus", lambda w: w.update(version=2)),
    ("PoseSeed", lambda w: w.update(version=3)),
    ("PoseSeed", lambda w: w.pop("components")),
    ("PoseSeed", lambda w: w.update(components=[])),
    ("PoseSeed", lambda w: w["components"][0].update(weight=0.0)),
    ("PoseSeed", lambda w: w["components"][1].pop("orientation_cov")),
    ("PoseSeed", lambda w: w["components"][1]["position"].update(shape=[4])),
])
def test_json_schema_rejects_what_the_decoder_rejects(schema: str, mutate: Any) -> None:
    """The schema is not vacuous: each change the decoder refuses also fails validation."""
    wire = _wire(golden_messages()[schema])
    mutate(wire)
    with pytest.raises(DecodeError):
        MESSAGE_TYPES[schema].decode(_pack(wire))
    assert list(_schema_validator(MESSAGE_TYPES[schema]).iter_errors(wire))


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_json_schema_lists_every_field(name: str) -> None:
    cls = MESSAGE_TYPES[name]
    doc = json_schema(cls)
    assert doc["title"] == f"hyloc.{name}"
    assert list(doc["properties"]) == list(HEADER_KEYS) + [f.name for f in cls._body_fields()]
    assert set(_wire(golden_messages()[name])) == set(doc["properties"])
