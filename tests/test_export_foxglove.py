"""`hyloc export foxglove` and `hyloc export png`: a real regression recording (plus the message types it lacks:
BEV, particles, tf/map_odom, replay events, and an undecodable payload) exported with the committed map, opened
with the `mcap` reader and every channel decoded with foxglove-sdk's own protobuf schema; values checked against
the hyloc messages they came from."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import foxglove.messages as fm
import numpy as np
import pytest
from mcap.reader import make_reader

from common import topics
from common.foxglove_channels import FoxgloveConverter, FoxgloveViewConfig, upper_to_cov
from common.geometry import Pose, invert_transform, matrix_to_quat, quat_to_matrix
from common.messages import (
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
)
from common.ndt_map import NdtMap
from common.recording import RecordingWriter, read_recording
from services.export.__main__ import main as export_main
from services.export.foxglove_read import message_class

REG = Path(__file__).resolve().parents[1] / "recordings" / "regression"
RECORDING, MAP = REG / "tiny_kidnap.mcap", REG / "tiny_map.npz"
P = "/" + topics.prefix()


def sdk_class(schema_name: str) -> Any:
    """The protobuf class of a Foxglove schema built from foxglove-sdk's own schema (not the file's)."""
    sdk_schema = getattr(fm, schema_name.removeprefix("foxglove.")).get_schema()
    return message_class(schema_name, sdk_schema.data), sdk_schema


def matrix(pose_pb: Any) -> np.ndarray:
    """A protobuf Pose or FrameTransform -> (4, 4)."""
    t = getattr(pose_pb, "position", None) or pose_pb.translation
    q = getattr(pose_pb, "orientation", None) or pose_pb.rotation
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.array([q.x, q.y, q.z, q.w]))
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def ellipsoid_cov(sphere: Any, n_sigma: float) -> np.ndarray:
    """The (3, 3) covariance a SpherePrimitive draws: axes of full length 2·n_sigma·σ along its orientation."""
    R = matrix(sphere.pose)[:3, :3]
    semi = np.array([sphere.size.x, sphere.size.y, sphere.size.z]) / (2 * n_sigma)
    return R @ np.diag(semi**2) @ R.T


def ns(ts: Any) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[Message]]]:
    """The regression recording's bytes, plus what it lacks, plus one garbage payload; and the decoded input."""
    path = tmp_path_factory.mktemp("fox") / "in.mcap"
    rng = np.random.default_rng(3)
    decoded: dict[str, list[Message]] = defaultdict(list)
    odom = {m.stamp_ns: m.T_odom_base.matrix() for m in map(lambda r: decode_message(r.payload),
                                                              read_recording(RECORDING, keys=[topics.key(topics.ODOM)]))
            if isinstance(m, Odometry)}
    with RecordingWriter(path) as w:
        for rec in read_recording(RECORDING):
            w.write(rec.key, rec.payload, rec.encoding, rec.log_time_ns)
            msg = decode_message(rec.payload)
            decoded[rec.key].append(msg)
            if isinstance(msg, PoseEstimate) and msg.T_map_base is not None and len(decoded["extra"]) < 3:
                t = msg.source_stamp_ns
                extras: list[Message] = [
                    BevImage(stamp_ns=t, image=rng.integers(0, 256, (40, 30), dtype=np.uint8), resolution_m=0.5,
                             size_m=20.0, z_min_m=-2.0, z_max_m=8.0, n_scans=3, source_stamp_ns=t),
                    ParticleSet(stamp_ns=t, source_stamp_ns=t,
                                poses=np.hstack([rng.normal(0, 5, (50, 3)),
                                                 matrix_to_quat(quat_to_matrix(rng.normal(size=(50, 4))))]),
                                weights=np.full(50, 1 / 50)),
                    # what mcl sends beside its estimate: T_map_odom = T_map_base · T_odom_base⁻¹
                    Transform(stamp_ns=t, T_map_odom=Pose.from_matrix(msg.T_map_base.matrix()
                                                                      @ invert_transform(odom[t]))),
                ]
                for m in extras:
                    key = topics.key({"BevImage": topics.BEV, "ParticleSet": topics.MCL_PARTICLES,
                                      "Transform": topics.TF_MAP_ODOM}[m.SCHEMA])
                    w.write(key, m.encode(), m.encoding(), rec.log_time_ns + 1)
                    decoded[key].append(m)
                decoded["extra"].append(msg)
        st = ReplayStatus(stamp_ns=decoded[topics.key(topics.MCL_POSE)][-1].stamp_ns + 1, source="nclt",
                          session="2012-02-12", progress=1.0, sensor_stamp_ns=1, state="finished",
                          events=({"type": "kidnap", "from_stamp_ns": 5, "to_stamp_ns": 9},))
        w.write(topics.key(topics.REPLAY_STATUS), st.encode(), st.encoding(), 2**62)
        decoded[topics.key(topics.REPLAY_STATUS)].append(st)
        w.write(topics.key(topics.GROUND_TRUTH), b"\x93not a message", "application/msgpack;PoseStamped/1", 2**62 + 1)
        w.write("hyloc/robot9/odom", decoded[topics.key(topics.ODOM)][0].encode(), "application/msgpack;Odometry/1",
                2**62 + 2)
    return path, decoded


@pytest.fixture(scope="module")
def exported(source: tuple[Path, dict[str, list[Message]]], tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[Path, dict[str, list[tuple[int, Any]]], str]:
    """Export through the CLI; every message of the output decoded with the SDK's schema, per topic."""
    out = tmp_path_factory.mktemp("fox") / "out.mcap"
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert export_main(["foxglove", str(source[0]), str(out), "--map", str(MAP), "--map-max-cells", "5000"]) == 0
    per_topic: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            assert schema is not None and schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            cls, sdk_schema = sdk_class(schema.name)
            assert schema.data == sdk_schema.data, schema.name  # the file carries the SDK's schema verbatim
            per_topic[channel.topic].append((msg.log_time, cls.FromString(msg.data)))
    return out, per_topic, buf.getvalue()


def test_every_channel_has_its_foxglove_type(exported: tuple[Path, dict[str, list[tuple[int, Any]]], str]) -> None:
    _, per_topic, _ = exported
    want = {name: cls.__name__ for name, cls in FoxgloveConverter().channels().items()}
    got = {t: type(msgs[0][1]).DESCRIPTOR.name for t, msgs in per_topic.items()}
    assert got == want  # all twelve channels, each of its type


def test_scans_and_transform_trees(source: tuple[Path, dict[str, list[Message]]],
                                   exported: tuple[Path, dict[str, list[tuple[int, Any]]], str]) -> None:
    _, decoded = source
    _, per_topic, _ = exported
    scans = [m for m in decoded[topics.key(topics.LIDAR_POINTS)] if isinstance(m, PointCloud)]
    clouds = per_topic[f"{P}/lidar/points"]
    assert len(clouds) == len(scans)
    first_time, cloud = clouds[0]
    assert first_time == scans[0].stamp_ns == ns(cloud.timestamp) and cloud.frame_id == "base_link"
    assert [(f.name, f.offset, f.type) for f in cloud.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7),
                                                                  ("intensity", 12, 1), ("ring", 13, 1)]
    rows = np.frombuffer(cloud.data, np.uint8).reshape(-1, cloud.point_stride)
    np.testing.assert_array_equal(rows[:, :12].copy().view("<f4").reshape(-1, 3), scans[0].points)
    np.testing.assert_array_equal(rows[:, 13], scans[0].ring)

    edges: dict[tuple[str, str], dict[int, np.ndarray]] = defaultdict(dict)
    for topic in ("/tf", "/tf_ground_truth"):
        for _, tf in per_topic[topic]:
            edges[(tf.parent_frame_id, tf.child_frame_id)][ns(tf.timestamp)] = matrix(tf)
    assert set(edges) == {("map", "odom"), ("odom", "base_link"), ("map", "gt/odom"), ("gt/odom", "gt/base_link")}
    # the ground truth's tree composes to the ground truth at every scan, despite keys arriving in any order
    gts = [m for m in decoded[topics.key(topics.GROUND_TRUTH)] if isinstance(m, PoseStamped)]
    assert len(edges[("map", "gt/odom")]) == len(gts)
    for g in gts:
        T = edges[("map", "gt/odom")][g.stamp_ns] @ edges[("gt/odom", "gt/base_link")][g.stamp_ns]
        np.testing.assert_allclose(T, g.T_map_base.matrix(), atol=1e-9)
    # the estimate's tree: map -> odom -> base_link is the estimate (mcl/pose), one map -> odom edge per scan
    ests = [m for m in decoded[topics.key(topics.MCL_POSE)] if isinstance(m, PoseEstimate) and m.T_map_base]
    tfs = {m.stamp_ns for m in decoded[topics.key(topics.TF_MAP_ODOM)]}
    assert len(edges[("map", "odom")]) == len(ests) and len(tfs) == 3
    for e in ests:  # where tf/map_odom was sent too, whichever came first gave the (same) edge
        T = edges[("map", "odom")][e.source_stamp_ns] @ edges[("odom", "base_link")][e.source_stamp_ns]
        assert e.T_map_base is not None
        np.testing.assert_allclose(T, e.T_map_base.matrix(), atol=1e-9)
    for tf_msg in decoded[topics.key(topics.TF_MAP_ODOM)]:
        assert isinstance(tf_msg, Transform)
        np.testing.assert_allclose(edges[("map", "odom")][tf_msg.stamp_ns], tf_msg.T_map_odom.matrix(), atol=1e-9)


def test_poses_particles_image_and_log(source: tuple[Path, dict[str, list[Message]]],
                                       exported: tuple[Path, dict[str, list[tuple[int, Any]]], str]) -> None:
    _, decoded = source
    _, per_topic, printed = exported
    gts = [m for m in decoded[topics.key(topics.GROUND_TRUTH)] if isinstance(m, PoseStamped)]
    got = per_topic[f"{P}/ground_truth"]
    assert [ns(p.timestamp) for _, p in got] == [g.stamp_ns for g in gts]
    np.testing.assert_allclose(matrix(got[7][1].pose), gts[7].T_map_base.matrix(), atol=1e-12)
    ests = [m for m in decoded[topics.key(topics.MCL_POSE)] if isinstance(m, PoseEstimate)]
    assert len(per_topic[f"{P}/mcl/pose"]) == sum(e.T_map_base is not None for e in ests)  # none while initialising
    seeds = decoded[topics.key(topics.GP_SEED)]
    seed_pb = per_topic[f"{P}/gp/seed"][0][1]
    np.testing.assert_allclose([seed_pb.pose.position.x, seed_pb.pose.position.y], seeds[0].position[:2])  # type: ignore[attr-defined]
    sphere = per_topic[f"{P}/gp/seed/covariance"][0][1].entities[0].spheres[0]
    # the ellipsoid's axes (2 σ semi-axes) and orientation give back the seed's position covariance
    np.testing.assert_allclose(ellipsoid_cov(sphere, 2.0), seeds[0].position_cov, atol=1e-9)  # type: ignore[attr-defined]
    # the recording's seeds are version 1: one component, its mean the seed's pose
    means = per_topic[f"{P}/gp/seed/components"]
    assert len(means) == len(seeds) and all(len(m.poses) == 1 for _, m in means)
    np.testing.assert_allclose(matrix(means[0][1].poses[0]), matrix(seed_pb.pose), atol=1e-12)

    parts = [m for m in decoded[topics.key(topics.MCL_PARTICLES)] if isinstance(m, ParticleSet)]
    pif = per_topic[f"{P}/mcl/particles"][1][1]
    assert pif.frame_id == "map" and len(pif.poses) == 50
    np.testing.assert_allclose(matrix(pif.poses[4])[:3, 3], parts[1].poses[4, :3], rtol=1e-6)
    bevs = [m for m in decoded[topics.key(topics.BEV)] if isinstance(m, BevImage)]
    img = per_topic[f"{P}/bev"][2][1]
    assert (img.width, img.height, img.step, img.encoding) == (30, 40, 30, "mono8")
    np.testing.assert_array_equal(np.frombuffer(img.data, np.uint8).reshape(40, 30), bevs[2].image)

    logs = [(lg.level, lg.name, lg.message) for _, lg in per_topic[f"{P}/log"]]
    statuses = [e.status for e in ests]
    changes = [s for i, s in enumerate(statuses) if i == 0 or s != statuses[i - 1]]
    assert [m.split(" -> ")[1].split(" ")[0] for lvl, n, m in logs if n == "mcl"] == changes
    assert any(lvl == 3 and "lost" in m for lvl, n, m in logs if n == "mcl")  # lost is a warning
    assert any(lvl == 3 and "type=kidnap" in m for lvl, n, m in logs if n == "replay")
    # the garbage payload was counted and reported, the other robot's key skipped; the rest exported
    assert "failed to decode 1, skipped 1" in printed


def test_map_scene_is_the_decimated_map(exported: tuple[Path, dict[str, list[tuple[int, Any]]], str]) -> None:
    _, per_topic, _ = exported
    ndt_map = NdtMap.load(MAP)
    (log_time, scene), = per_topic["/hyloc/map"]
    first = min(t for msgs in per_topic.values() for t, _ in msgs)
    assert log_time == first  # there from the start of playback
    cubes = scene.entities[0].cubes
    assert scene.entities[0].frame_id == "map" and 4990 <= len(cubes) <= 5000 < len(ndt_map.fine)
    centres = np.array([[c.pose.position.x, c.pose.position.y, c.pose.position.z] for c in cubes])
    lookup = {tuple(np.round(m, 9)) for m in ndt_map.fine.means}
    assert all(tuple(np.round(c, 9)) in lookup for c in centres)  # every cube sits on a real cell
    assert {c.size.x for c in cubes} == {ndt_map.fine.resolution}


def test_map_ellipsoids_give_back_the_cell_covariances() -> None:
    ndt_map = NdtMap.load(MAP)
    conv = FoxgloveConverter(FoxgloveViewConfig(map_shape="ellipsoids", map_max_cells=200, map_sigma=3.0))
    scene = conv.map_scene(ndt_map, 7).message
    sph = scene.encode()  # the SDK encodes it
    cls, _ = sdk_class("foxglove.SceneUpdate")
    spheres = cls.FromString(sph).entities[0].spheres
    assert len(spheres) == 200
    covs = {tuple(np.round(m, 9)): c for m, c in zip(ndt_map.fine.means, upper_to_cov(ndt_map.fine.covs), strict=True)}
    for s in spheres[::17]:
        cov = covs[tuple(np.round([s.pose.position.x, s.pose.position.y, s.pose.position.z], 9))]
        # a reflection from eigh would come out of the quaternion as another rotation: the covariance shows it
        np.testing.assert_allclose(ellipsoid_cov(s, 3.0), cov, atol=1e-9)


def test_png_top_view_from_the_export(exported: tuple[Path, dict[str, list[tuple[int, Any]]], str],
                                      tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, per_topic, _ = exported
    png = tmp_path / "top.png"
    assert export_main(["png", str(out), str(png)]) == 0
    printed = capsys.readouterr().out
    n_gt, n_est = len(per_topic[f"{P}/ground_truth"]), len(per_topic[f"{P}/mcl/pose"])
    n_cells = len(per_topic["/hyloc/map"][0][1].entities[0].cubes)
    assert f"map_cells {n_cells}, ground_truth {n_gt}, estimate {n_est}, seeds" in printed
    assert "particle_sets 3" in printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert export_main(["png", str(out), str(png / "under_a_file.png")]) == 1  # one line, no traceback
    assert "under_a_file.png: cannot write the top view" in capsys.readouterr().err


def test_bad_inputs_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.mcap"
    assert export_main(["foxglove", str(tmp_path / "missing.mcap"), str(out)]) == 1
    assert "missing.mcap: recording not found" in capsys.readouterr().err and not out.exists()
    assert export_main(["foxglove", str(RECORDING), str(RECORDING)]) == 1
    assert "must differ from the input" in capsys.readouterr().err
    assert export_main(["png", str(RECORDING), str(tmp_path / "a.png")]) == 1  # a hyloc recording, not an export
    assert "expected a protobuf Foxglove schema" in capsys.readouterr().err
    assert export_main(["foxglove", str(RECORDING), str(out), "--map-max-cells", "0"]) == 1
    assert "map_max_cells" in capsys.readouterr().err


def test_bridge_core_resends_the_map_on_its_period() -> None:
    from services.foxglove.core import BridgeCore

    core = BridgeCore(FoxgloveConverter(FoxgloveViewConfig(map_max_cells=10)), NdtMap.load(MAP), map_period_ns=100)
    assert [it.log_time_ns for it in core.due(1_000)] == [0]  # at once, before any data
    assert core.due(1_050) == []
    rec = next(iter(read_recording(RECORDING, keys=[topics.key(topics.GROUND_TRUTH)])))
    items = core.on_sample(rec.key, rec.payload, rec.encoding)
    assert [it.topic for it in items] == [f"{P}/ground_truth"]
    assert core.on_sample(rec.key, b"\xc1", rec.encoding) == [] and core.converter.stats.bad == 1
    resent = core.due(1_100)
    assert [it.log_time_ns for it in resent] == [rec.publish_time_ns] and core.map_sent == 2  # on the data's timeline


def test_shipped_layout_is_current_and_names_real_channels(tmp_path: Path) -> None:
    import json

    out = tmp_path / "layout.json"
    assert export_main(["layout", "-o", str(out)]) == 0
    shipped = Path(__file__).resolve().parents[1] / "foxglove" / "hyloc_layout.json"
    assert out.read_text() == shipped.read_text()  # regenerate with `hyloc export layout` when channels change
    lay = json.loads(shipped.read_text())
    three_d, side = lay["content"]["items"][0]["content"], lay["content"]["items"][1]["content"]
    channels = FoxgloveConverter().channels()
    assert three_d["panelType"] == "ThreeDee" and set(three_d["config"]["topics"]) <= set(channels)
    image, logs = (item["content"] for item in side["items"])
    assert channels[image["config"]["imageMode"]["imageTopic"]] is fm.RawImage
    assert channels[logs["config"]["topicToRender"]] is fm.Log


def test_top_view_leaves_kidnap_jumps_out_of_the_track() -> None:
    from services.export.top_view import break_jumps

    xy = np.array([[0.0, 0.0], [1.0, 0.0], [40.0, 0.0], [41.0, 0.5]])
    out = break_jumps(xy, 5.0)
    assert out.shape == (5, 2) and np.isnan(out[2]).all()
    np.testing.assert_array_equal(out[[0, 1, 3, 4]], xy)


def test_a_multimodal_seed_draws_every_component_by_weight() -> None:
    """Export and bridge: one ellipsoid per component (its covariance), heaviest first and most opaque, and every
    component's mean pose; the seed's own pose is the heaviest component."""
    from services.foxglove.core import BridgeCore

    yaw = [0.0, 1.0, -2.0]
    comps = [SeedComponent(w, np.array([10.0 * i, -5.0 * i, 0.5]), np.diag([1.0 + i, 2.0, 0.25 + i]) + 0.3 * (i == 2),
                           np.array([0.0, 0.0, np.sin(y / 2), np.cos(y / 2)]), np.diag([0.01, 0.01, 0.1]))
             for i, (w, y) in enumerate(zip((2.0, 5.0, 3.0), yaw, strict=True))]
    seed = PoseSeed.from_components(stamp_ns=9, source_stamp_ns=8, components=comps, world_id="w")
    by_weight = [comps[1], comps[2], comps[0]]  # 0.5, 0.3, 0.2
    for convert in (FoxgloveConverter().convert_payload, BridgeCore(FoxgloveConverter()).on_sample):
        got = convert(topics.key(topics.GP_SEED), seed.encode(), seed.encoding())
        assert all(it.log_time_ns == 8 for it in got)
        # the SDK's objects are opaque: read them back through their protobuf schema, as a viewer does
        items = {it.topic: sdk_class("foxglove." + type(it.message).__name__)[0].FromString(it.message.encode())
                 for it in got}
        assert set(items) == {f"{P}/gp/seed", f"{P}/gp/seed/covariance", f"{P}/gp/seed/components"}
        np.testing.assert_allclose(matrix(items[f"{P}/gp/seed"].pose)[:3, 3], comps[1].position)
        ent = items[f"{P}/gp/seed/covariance"].entities[0]
        assert len(ent.spheres) == 3
        for sphere, c in zip(ent.spheres, by_weight, strict=True):
            np.testing.assert_allclose(ellipsoid_cov(sphere, 2.0), c.position_cov, atol=1e-9)
            np.testing.assert_allclose(matrix(sphere.pose)[:3, 3], c.position)
        alphas = [sp.color.a for sp in ent.spheres]
        assert alphas[0] > alphas[1] > alphas[2] > 0
        assert {kv.key: kv.value for kv in ent.metadata}["weights"] == "0.5, 0.3, 0.2"
        poses = items[f"{P}/gp/seed/components"].poses
        for pose_pb, c in zip(poses, by_weight, strict=True):
            np.testing.assert_allclose(matrix(pose_pb), Pose(c.position, c.quaternion).matrix(), atol=1e-12)


def test_a_message_on_the_wrong_key_is_counted_not_drawn() -> None:
    # a ground truth published on mcl/pose must not show as the estimate (nor as ground truth: its key is wrong)
    conv = FoxgloveConverter()
    gt = PoseStamped(stamp_ns=5, T_map_base=Pose(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0])))
    wrong = topics.key(topics.MCL_POSE)
    assert conv.convert_payload(wrong, gt.encode(), gt.encoding()) == []
    assert conv.stats.bad_per_key == {wrong: 1}
    assert "expected 'PoseEstimate', found 'PoseStamped'" in conv.stats.first_error[wrong]
    items = conv.convert_payload(topics.key(topics.GROUND_TRUTH), gt.encode(), gt.encoding())
    assert [it.topic for it in items] == [f"{P}/ground_truth"] and conv.stats.bad == 1


def test_bridge_on_a_taken_port_is_a_config_error() -> None:
    import socket

    import foxglove

    from common.errors import ConfigError
    from services.foxglove.config import FoxgloveBridgeConfig
    from services.foxglove.node import start_server

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=rf"cannot serve ws://127\.0\.0\.1:{port} .*Address already in use"):
            start_server(FoxgloveBridgeConfig(port=port), foxglove.Context())
