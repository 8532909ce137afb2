"""The zenoh-cli decoder's summaries (services/zenoh_codec): every message type on its key, @info, and bad payloads
as one line; the entry point zenoh-cli loads."""

from __future__ import annotations

import math
import re
from importlib.metadata import entry_points

import msgpack
import numpy as np
import pytest

from common import topics
from common.geometry import Pose
from common.messages import (
    MESSAGE_TYPES,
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
)
from services.zenoh_codec import plugin
from services.zenoh_codec.summary import array_summary, stamp, summarize

T = 1_328_000_000_103_333_001  # 19 digits: a float would lose the last ones
YAW = 0.5  # rad = 28.65°


def pose(x: float, y: float, z: float, yaw: float = YAW) -> Pose:
    return Pose(np.array([x, y, z]), np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]))


def cov6(sd_xyz: float, sd_rpy: float) -> np.ndarray:
    return np.diag([sd_xyz**2] * 3 + [sd_rpy**2] * 3)


def examples(rng: np.random.Generator) -> dict[str, Message]:
    n = 100_000  # a 1.4 MB scan: the summary must stay one short line
    pts = rng.uniform(-60.0, 60.0, (n, 3)).astype(np.float32)
    return {
        topics.LIDAR_POINTS: PointCloud(stamp_ns=T, seq=7, points=pts,
                                        intensity=rng.integers(3, 200, n, dtype=np.uint8),
                                        ring=rng.integers(0, 32, n, dtype=np.uint8)),
        topics.ODOM: Odometry(stamp_ns=T, seq=8, T_odom_base=pose(1.5, -2.25, 0.125), covariance=cov6(0.1, 0.01)),
        topics.GROUND_TRUTH: PoseStamped(stamp_ns=T, T_map_base=pose(10.0, 20.0, 0.5, -1.0)),
        topics.BEV: BevImage(stamp_ns=T, image=rng.integers(0, 256, (50, 40), dtype=np.uint8), resolution_m=0.25,
                             size_m=12.5, z_min_m=-2.0, z_max_m=8.0, n_scans=10, source_stamp_ns=T,
                             window_reset=True, reset_reason="odometry gap of 1.5 s"),
        topics.GP_SEED: PoseSeed(stamp_ns=T + 40_000_000, source_stamp_ns=T, position=np.array([3.0, 4.0, 1.0]),
                                 position_cov=np.diag([4.0, 9.0, 0.25]), quaternion=pose(0, 0, 0).quaternion,
                                 orientation_cov=np.diag([0.0225, 0.0225, 0.25]), world_id="nclt:0123456789abcdef",
                                 latency_ms=41.5),
        topics.MCL_POSE: PoseEstimate(stamp_ns=T, source_stamp_ns=T, T_map_base=pose(-7.0, 8.0, 1.0),
                                      covariance=cov6(0.2, math.radians(2.0)), status="localised",
                                      n_particles=1000, n_eff=412.5, update_ms=23.25),
        topics.MCL_PARTICLES: ParticleSet(stamp_ns=T, source_stamp_ns=T,
                                          poses=rng.normal(0.0, 1.0, (64, 7)).astype(np.float32),
                                          weights=np.full(64, 1 / 64, np.float32)),
        topics.TF_MAP_ODOM: Transform(stamp_ns=T, T_map_odom=pose(100.0, -50.0, 0.0, 0.0)),
        topics.REPLAY_STATUS: ReplayStatus(stamp_ns=T, source="nclt", session="2012-02-12", progress=0.25,
                                           sensor_stamp_ns=T, rate=2.0, messages_published=1234,
                                           events=({"type": "kidnap", "from_stamp_ns": 1, "to_stamp_ns": 2},)),
    }


@pytest.fixture(scope="module")
def msgs() -> dict[str, Message]:
    return examples(np.random.default_rng(0))


def line_of(suffix: str, msg: Message) -> str:
    out = summarize(topics.key(suffix), msg.encode())
    assert "\n" not in out and len(out) < 400, out
    assert out.startswith(f"{topics.key(suffix)} {msg.SCHEMA}/{msg.VERSION} #{msg.seq} {stamp(msg.stamp_ns)}")
    return out


def test_every_message_type_has_an_example_on_its_key(msgs: dict[str, Message]) -> None:
    assert {type(m).__name__ for m in msgs.values()} == set(MESSAGE_TYPES)
    assert {s: type(m).SCHEMA for s, m in msgs.items()} == topics.SCHEMA_OF


def test_stamp_is_the_exact_integer() -> None:
    assert stamp(T) == "t=1328000000.103333001"
    assert stamp(5) == "t=0.000000005"


def test_point_cloud_shows_shapes_dtypes_and_ranges_not_points(msgs: dict[str, Message]) -> None:
    m = msgs[topics.LIDAR_POINTS]
    assert isinstance(m, PointCloud)
    out = line_of(topics.LIDAR_POINTS, m)
    assert len(m.encode()) > 1_000_000
    assert "[base_link]" in out
    lo, hi = float(m.points.min()), float(m.points.max())
    assert f"points (100000, 3) <f4 [{lo:.4g}, {hi:.4g}]" in out
    assert f"intensity (100000,) |u1 [{m.intensity.min()}, {m.intensity.max()}]" in out
    assert f"ring (100000,) |u1 [0, {m.ring.max()}]" in out


def test_poses_show_xyz_and_yaw(msgs: dict[str, Message]) -> None:
    assert "T_odom_base xyz (1.500, -2.250, 0.125) m yaw 28.65°" in line_of(topics.ODOM, msgs[topics.ODOM])
    gt = line_of(topics.GROUND_TRUTH, msgs[topics.GROUND_TRUTH])
    assert "[map] | T_map_base xyz (10.000, 20.000, 0.500) m yaw -57.30°" in gt
    tf = line_of(topics.TF_MAP_ODOM, msgs[topics.TF_MAP_ODOM])
    assert "child_frame_id odom" in tf and "T_map_odom xyz (100.000, -50.000, 0.000) m yaw 0.00°" in tf


def test_covariances_show_standard_deviations(msgs: dict[str, Message]) -> None:
    odom = line_of(topics.ODOM, msgs[topics.ODOM])
    assert f"covariance σ xyz (0.1, 0.1, 0.1) m rpy ({math.degrees(0.01):.3g}, " in odom
    est = line_of(topics.MCL_POSE, msgs[topics.MCL_POSE])
    assert "covariance σ xyz (0.2, 0.2, 0.2) m rpy (2, 2, 2)°" in est
    bare = Odometry(stamp_ns=T, T_odom_base=pose(0, 0, 0), covariance=None)
    assert line_of(topics.ODOM, bare).endswith("| covariance none")


def test_pose_estimate_fields_and_initialising(msgs: dict[str, Message]) -> None:
    out = line_of(topics.MCL_POSE, msgs[topics.MCL_POSE])
    assert "source_stamp_ns = t | T_map_base xyz (-7.000, 8.000, 1.000) m yaw 28.65°" in out
    assert "status localised | n_particles 1000 | n_eff 412.5 | update_ms 23.25" in out
    init = PoseEstimate(stamp_ns=T, source_stamp_ns=T, T_map_base=None, covariance=None, status="initialising",
                        n_particles=0, n_eff=0.0, update_ms=1.0)
    assert "T_map_base none | covariance none | status initialising" in line_of(topics.MCL_POSE, init)


def test_pose_seed(msgs: dict[str, Message]) -> None:
    out = line_of(topics.GP_SEED, msgs[topics.GP_SEED])
    assert "source_stamp_ns t-40.000 ms" in out  # the scan it came from, 40 ms before the seed's stamp
    assert "position (3.000, 4.000, 1.000) m | position_cov σ xyz (2, 3, 0.5) m | yaw 28.65°" in out
    assert "orientation_cov σ rpy (8.59, 8.59, 28.6)°" in out
    assert "world_id nclt:0123456789abcdef | latency_ms 41.5" in out


def test_multimodal_seed_shows_its_components_and_a_v1_seed_its_version() -> None:
    q = pose(0, 0, 0).quaternion
    comps = [SeedComponent(w, np.array(p), np.eye(3), q, np.eye(3) * 0.01)
             for w, p in ((1.0, [30.0, 4.0, 0.0]), (5.0, [3.0, 4.0, 0.0]), (2.0, [3.0, -20.0, 0.0]),
                          (2.0, [0.0, 0.0, 0.0]))]
    seed = PoseSeed.from_components(stamp_ns=T, source_stamp_ns=T, components=comps, world_id="w")
    out = line_of(topics.GP_SEED, seed)
    # heaviest weights first (stable among equals), the rest elided; the farthest mean 27 m from the heaviest's
    assert out.startswith(f"{topics.key(topics.GP_SEED)} PoseSeed/2 ")
    assert "position (3.000, 4.000, 0.000) m" in out  # the top level: the heaviest component
    assert out.endswith(" | 4 components w 0.5, 0.2, 0.2, … within 27.0 m"), out
    one = PoseSeed(stamp_ns=T, source_stamp_ns=T, position=np.zeros(3), position_cov=np.eye(3), quaternion=q,
                   orientation_cov=np.eye(3), world_id="w")
    assert "components" not in line_of(topics.GP_SEED, one)  # one component: nothing beyond the fields
    # a version-1 payload (recorded before version 2) decodes and says its version
    wire = msgpack.unpackb(one.encode(), raw=False)
    wire["version"] = 1
    del wire["components"]
    v1 = summarize(topics.key(topics.GP_SEED), msgpack.packb(wire, use_bin_type=True))
    assert v1.startswith(f"{topics.key(topics.GP_SEED)} PoseSeed/1 #0 ") and "world_id w" in v1, v1


def test_bev_particles_and_replay_status(msgs: dict[str, Message]) -> None:
    bev = msgs[topics.BEV]
    assert isinstance(bev, BevImage)
    out = line_of(topics.BEV, bev)
    assert f"image (50, 40) |u1 [{bev.image.min()}, {bev.image.max()}] | resolution_m 0.25 | size_m 12.5" in out
    assert "z_min_m -2 | z_max_m 8 | n_scans 10 | source_stamp_ns = t | window_reset | reset_reason odometry gap" \
        in out
    quiet = BevImage(stamp_ns=T, image=np.zeros((4, 4), np.uint8), resolution_m=1.0, size_m=4.0, z_min_m=0.0,
                     z_max_m=1.0, n_scans=1, source_stamp_ns=T)
    assert "window_reset" not in line_of(topics.BEV, quiet) and "reset_reason" not in line_of(topics.BEV, quiet)
    parts = msgs[topics.MCL_PARTICLES]
    assert isinstance(parts, ParticleSet)
    out = line_of(topics.MCL_PARTICLES, parts)
    assert f"poses (64, 7) <f4 [{parts.poses.min():.4g}, {parts.poses.max():.4g}] | weights (64,) <f4 " \
           f"[0.01562, 0.01562]" in out
    st = line_of(topics.REPLAY_STATUS, msgs[topics.REPLAY_STATUS])
    assert "source nclt | session 2012-02-12 | progress 0.25 | sensor_stamp_ns = t | rate 2 | state playing" in st
    assert "messages_published 1234 | events 1 (kidnap)" in st
    assert " [" not in st.split("|")[0]  # no frame: ReplayStatus has none


def test_array_summary_counts_non_finite_and_empty() -> None:
    a = np.array([1.0, np.nan, -3.0, np.inf], np.float32)
    assert array_summary(a) == "(4,) <f4 [-3, 1] (2 non-finite)"
    assert array_summary(np.full(3, np.nan)) == "(3,) <f8 all 3 non-finite"
    assert array_summary(np.zeros((0, 3), np.float32)) == "(0, 3) <f4 empty"
    assert array_summary(np.array([5, -2], np.int64)) == "(2,) <i8 [-2, 5]"


def test_a_key_without_a_known_type_decodes_by_the_header(msgs: dict[str, Message]) -> None:
    m = msgs[topics.GROUND_TRUTH]
    assert summarize("hyloc/robot0/my/own", m.encode()) == \
        summarize(topics.key(topics.GROUND_TRUTH), m.encode()).replace("ground_truth", "my/own", 1)
    assert summarize("elsewhere", m.encode()).startswith("elsewhere PoseStamped/1 ")


def test_info_payload() -> None:
    # the map common.bus.Bus.info() replies on hyloc/@info/<robot>/<service>
    info = {"service": "bev", "robot": "robot0", "pid": 4242, "started_ns": T, "zid": "ab12",
            "publishes": ["hyloc/robot0/bev"], "subscribes": ["hyloc/robot0/lidar/points", "hyloc/robot0/odom"],
            "counters": {"in": 120, "out": 10, "dropped": 0, "bad": 1}}
    out = summarize(topics.info_key("bev"), msgpack.packb(info, use_bin_type=True))
    assert out == ("hyloc/@info/robot0/bev info | service bev | robot robot0 | pid 4242 | "
                   "started_ns t=1328000000.103333001 | zid ab12 | publishes hyloc/robot0/bev | "
                   "subscribes hyloc/robot0/lidar/points, hyloc/robot0/odom | "
                   "counters in 120, out 10, dropped 0, bad 1")
    idle = summarize(topics.info_key("router"), msgpack.packb({"service": "router", "publishes": []}))
    assert idle.endswith("info | service router | publishes none")
    huge = summarize(topics.info_key("x"), msgpack.packb({"blob": "y" * 1_000_000}))
    assert len(huge) < 300


ERROR = re.compile(r"^(\S+) hyloc: cannot decode (\d+) bytes: .+$")


def assert_error_line(out: str, key: str, n: int, *fragments: str) -> None:
    m = ERROR.match(out)
    assert m and m.group(1) == key and int(m.group(2)) == n and "\n" not in out, out
    for f in fragments:
        assert f in out, out


def test_bad_payloads_give_one_clear_line(msgs: dict[str, Message]) -> None:
    k = topics.key(topics.ODOM)
    assert_error_line(summarize(k, b"\x93garbage"), k, 8, "Odometry", "not a msgpack map")
    assert_error_line(summarize(k, b""), k, 0, "Odometry")
    # another message on the key: the key tells the expected type
    scan = msgs[topics.LIDAR_POINTS].encode()
    assert_error_line(summarize(k, scan), k, len(scan), "Odometry.schema: expected 'Odometry', found 'PointCloud'")
    # a version this reader does not know
    wire = msgs[topics.ODOM].to_wire() | {"version": 99}
    assert_error_line(summarize(k, msgpack.packb(wire, use_bin_type=True)), k,
                      len(msgpack.packb(wire, use_bin_type=True)), "Odometry.version: expected 1, found 99")
    # a truncated scan: one line, not the megabyte
    cut = scan[: len(scan) // 2]
    out = summarize(topics.key(topics.LIDAR_POINTS), cut)
    assert_error_line(out, topics.key(topics.LIDAR_POINTS), len(cut), "PointCloud")
    assert len(out) < 600
    # an unknown schema where the key does not say
    other = msgpack.packb({"schema": "Nope", "version": 1, "stamp_ns": 1, "seq": 0, "frame_id": ""})
    assert_error_line(summarize("hyloc/robot0/x", other), "hyloc/robot0/x", len(other), "found 'Nope'")
    # @info that is not a map
    ik = topics.info_key("bev")
    assert_error_line(summarize(ik, msgpack.packb([1, 2])), ik, 3, "expected a msgpack map")
    assert_error_line(summarize(ik, b"\xc1"), ik, 1, "not a msgpack map")


def test_random_and_mangled_payloads_never_raise(msgs: dict[str, Message]) -> None:
    rng = np.random.default_rng(1)
    payloads = [rng.bytes(int(n)) for n in rng.integers(0, 300, 200)]
    for m in msgs.values():  # real payloads with bytes flipped: header intact, body broken
        b = bytearray(m.encode()[:5000])
        for i in rng.integers(0, len(b), 20):
            b[i] = int(rng.integers(0, 256))
        payloads.append(bytes(b))
    for suffix in [*topics.SCHEMA_OF, "unknown"]:
        k = topics.key(suffix)
        for p in payloads:
            out = summarize(k, p)
            assert "\n" not in out and out.startswith(f"{k} "), out


def test_plugin_decode_takes_a_key_expr_and_never_raises(monkeypatch: pytest.MonkeyPatch,
                                                         msgs: dict[str, Message]) -> None:
    class KeyExpr:  # zenoh-cli passes sample.key_expr, which prints as the key
        def __str__(self) -> str:
            return "hyloc/robot0/odom"

    payload = msgs[topics.ODOM].encode()
    assert plugin.decode(KeyExpr(), payload) == summarize("hyloc/robot0/odom", payload)

    def broken(key: str, value: bytes) -> str:
        raise ZeroDivisionError("a summary bug")

    monkeypatch.setattr(plugin, "summarize", broken)
    assert plugin.decode(KeyExpr(), payload) == \
        f"hyloc/robot0/odom hyloc: decoder failed on {len(payload)} bytes: ZeroDivisionError: a summary bug"


def test_entry_point_is_registered_for_zenoh_cli() -> None:
    eps = [ep for ep in entry_points(group="zenoh_cli.codecs.decoders") if ep.name == "hyloc"]
    assert len(eps) == 1, "pip install -e . registers it (pyproject [project.entry-points])"
    assert eps[0].load() is plugin.decode
