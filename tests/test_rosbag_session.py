"""common/rosbag_session: a bag written with rosbags (ROS 2 MCAP, ROS 2 SQLite3, ROS 1) reads as its NCLT twin;
PointCloud2 layouts decode vectorised, unusable ones fail naming bag, topic and field; a bag root opens by date
for the map builder and the GP dataset, which then give what they give on the NCLT root (issue 10)."""

from __future__ import annotations

import dataclasses
import datetime
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.errors import ConfigError, DatasetError
from common.geometry import euler_to_matrix, make_transform
from common.nclt import NcltSession
from common.ndt_map import NdtMapConfig
from common.rosbag_session import (
    SPEC_FILE,
    BagTopics,
    RosbagSession,
    decode_pointcloud2,
    open_session,
    pose6_to_matrix,
)
from tests.support.handmade_nclt import write_session
from tests.support.rosbag_twin import GT, ODOM, POINTS, STORAGES, bag_path, write_twin

DATE = "2012-02-12"
STAMP_DAY = "2012-01-31"  # the UTC day of tests/support/handmade_nclt's stamps
TOPICS = BagTopics(POINTS, ODOM, GT)


@pytest.fixture(scope="module")
def nclt(tmp_path_factory: pytest.TempPathFactory) -> NcltSession:
    root = write_session(tmp_path_factory.mktemp("rosbag_nclt") / "nclt", DATE, n_scans=12)
    return NcltSession.open(root, DATE)


@pytest.fixture(scope="module")
def twins(nclt: NcltSession, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("rosbag_twins")
    return {st: write_twin(nclt, bag_path(out, st), st) for st in STORAGES}


@pytest.mark.parametrize("storage", STORAGES)
def test_bag_reads_as_its_nclt_twin(nclt: NcltSession, twins: dict[str, Path], storage: str) -> None:
    b = RosbagSession(twins[storage], TOPICS)
    # its name is not a date: the UTC day of its first message (the handmade stamps start on 2012-01-31)
    first = min(int(nclt.odometry.stamps_ns[0]), int(nclt.ground_truth.stamps_ns[0]))
    assert b.date == datetime.datetime.fromtimestamp(first / 1e9, datetime.UTC).date().isoformat() == STAMP_DAY
    np.testing.assert_array_equal(b.stamps_ns, nclt.stamps_ns)
    np.testing.assert_allclose(b.T_odom_base, nclt.T_odom_base, atol=1e-12)
    assert b.T_map_base is not None
    np.testing.assert_allclose(b.T_map_base, nclt.T_map_base, atol=1e-12)
    assert b.odometry.cov is not None and nclt.odometry.cov is not None
    np.testing.assert_array_equal(b.odometry.cov, nclt.odometry.cov)
    assert len(b.odometry) == len(nclt.odometry)
    for i in [0, 1, 2, 7, 3, 11, 11, 0]:  # sequential, a jump ahead, back: the cursor and the seek
        a, c = nclt.scan(i), b.scan(i)
        np.testing.assert_array_equal(c.points_base, a.points_base)
        np.testing.assert_array_equal(c.intensity, a.intensity)
        np.testing.assert_array_equal(c.laser_id, a.laser_id)
        assert c.stamp_ns == a.stamp_ns and c.index == i
    assert b.skipped["nan_points"] == 0 and not any(b.skipped.values())


def test_without_ground_truth_nothing_is_invented(twins: dict[str, Path]) -> None:
    b = RosbagSession(twins["mcap"], BagTopics(POINTS, ODOM))
    assert b.T_map_base is None and b.ground_truth is None and b.scan(0).T_map_base is None


def test_T_base_lidar_brings_the_cloud_into_base_link(nclt: NcltSession, tmp_path: Path) -> None:
    T = pose6_to_matrix([0.3, -0.1, 0.9, 0.02, -0.03, 1.2], "test")
    p = write_twin(nclt, tmp_path / "lidar.bag", "ros1", T_base_lidar=T)
    raw = RosbagSession(p, TOPICS)
    b = RosbagSession(p, BagTopics(POINTS, ODOM, GT, T))
    for i in (0, 5):
        np.testing.assert_allclose(b.scan(i).points_base, nclt.scan(i).points_base, atol=2e-5)
        assert not np.allclose(raw.scan(i).points_base, nclt.scan(i).points_base, atol=0.05)
    with pytest.raises(ConfigError, match=r"--T-base-lidar.*6 finite numbers"):
        pose6_to_matrix([1.0, 2.0], "--T-base-lidar")


# ------------------------------------------------------------------ PointCloud2 layouts


def _types() -> Any:
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE).types


def _cloud(fields: list[tuple[str, int, int]], data: bytes, width: int, height: int = 1, point_step: int = 16,
           row_step: int | None = None, big: bool = False) -> Any:
    t = _types()
    F, H, Time = t["sensor_msgs/msg/PointField"], t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]
    return t["sensor_msgs/msg/PointCloud2"](
        header=H(stamp=Time(sec=1, nanosec=0), frame_id="lidar"), height=height, width=width,
        fields=[F(name=n, offset=o, datatype=d, count=1) for n, o, d in fields], is_bigendian=big,
        point_step=point_step, row_step=width * point_step if row_step is None else row_step,
        data=np.frombuffer(data, np.uint8), is_dense=False)


def test_float64_big_endian_padded_rows_with_nan_points() -> None:
    rng = np.random.default_rng(0)
    h, w, step, row = 3, 5, 40, 5 * 40 + 8  # 8 bytes of padding after every row
    xyz = rng.normal(0, 10, (h, w, 3))
    xyz[1, 2, 1] = np.nan  # dropped and counted
    xyz[2, 4, 0] = np.inf
    inten = rng.integers(0, 4000, (h, w)).astype(np.uint16)
    buf = np.zeros((h, row), np.uint8)
    rec = np.zeros((h, w), np.dtype({"names": ["x", "y", "z", "intensity"], "formats": [">f8", ">f8", ">f8", ">u2"],
                                     "offsets": [8, 16, 24, 36], "itemsize": step}))
    rec["x"], rec["y"], rec["z"], rec["intensity"] = xyz[..., 0], xyz[..., 1], xyz[..., 2], inten
    buf[:, : w * step] = rec.view(np.uint8).reshape(h, w * step)
    msg = _cloud([("x", 8, 8), ("y", 16, 8), ("z", 24, 8), ("intensity", 36, 4)], buf.tobytes(), w, h, step, row,
                 big=True)
    pts, i8, ring, n_nan = decode_pointcloud2(msg, "bag.db3: topic '/c'")
    ok = np.all(np.isfinite(xyz.reshape(-1, 3)), axis=1)
    assert n_nan == 2 and pts.dtype == np.float32 and pts.shape == (13, 3)
    np.testing.assert_allclose(pts, xyz.reshape(-1, 3)[ok].astype(np.float32))
    np.testing.assert_array_equal(i8, np.minimum(inten.reshape(-1)[ok], 255))  # NCLT's 0-255 scale, clipped
    np.testing.assert_array_equal(ring, 0)  # no ring field


def test_float32_intensity_rounds_and_nan_points_are_counted() -> None:
    pts = np.array([[1, 2, 3, 7.6], [np.nan, 0, 0, 1], [4, 5, 6, 300.0]], "<f4")
    msg = _cloud([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)], pts.tobytes(), 3)
    p, i8, _, n_nan = decode_pointcloud2(msg, "x")
    np.testing.assert_array_equal(p, pts[[0, 2], :3])
    np.testing.assert_array_equal(i8, [8, 255])
    assert n_nan == 1


@pytest.mark.parametrize(("fields", "data_len", "step", "match"), [
    ([("x", 0, 7), ("y", 4, 7)], 16, 16, "no field 'z'.*found \\['x', 'y'\\]"),
    ([("x", 0, 7), ("y", 4, 7), ("z", 12, 8)], 16, 16, "field 'z' at offset 12.*beyond point_step 16"),
    ([("x", 0, 7), ("y", 4, 7), ("z", 8, 9)], 16, 16, "field 'z' has datatype 9"),
    ([("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 20, 16, "need 32 bytes, found 20"),
])
def test_unusable_layouts_name_bag_topic_and_field(fields: list[tuple[str, int, int]], data_len: int, step: int,
                                                   match: str) -> None:
    msg = _cloud(fields, bytes(data_len), 2, point_step=step)
    with pytest.raises(DatasetError, match="run.bag: topic '/velodyne_points': .*" + match):
        decode_pointcloud2(msg, "run.bag: topic '/velodyne_points'")


def test_wrong_or_missing_topics_are_named(twins: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="run_mcap: no topic '/scan'"):
        RosbagSession(twins["mcap"], BagTopics("/scan", ODOM))
    with pytest.raises(DatasetError, match="topic '/odom' is nav_msgs/msg/Odometry, expected sensor_msgs"):
        RosbagSession(twins["sqlite3"], BagTopics(ODOM, ODOM))
    (tmp_path / "x.mcap").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"x\.mcap: expected a ROS 1 \.bag file or a ROS 2 bag directory"):
        RosbagSession(tmp_path / "x.mcap", TOPICS)



def test_a_bag_damaged_after_its_index_is_a_dataset_error(twins: dict[str, Path], tmp_path: Path) -> None:
    # ROS 1 records are header_len, header, data_len, data: a message record claiming 2 GiB of data opens (the
    # index at the end is intact) and then fails mid-read, inside rosbags
    raw = bytearray(twins["ros1"].read_bytes())
    h = raw.find(b"\x04\x00\x00\x00op=\x02") - 4  # the first message record (its header starts with op=0x02)
    data_len_at = h + 4 + int.from_bytes(raw[h:h + 4], "little")
    raw[data_len_at:data_len_at + 4] = (2**31 - 1).to_bytes(4, "little")
    bad = tmp_path / "damaged.bag"
    bad.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"damaged\.bag: cannot read the messages of \[.*'/odom'.*\] "
                                           r"\(a damaged bag\?\): ReaderError"):
        RosbagSession(bad, TOPICS)

# ------------------------------------------------------------------ bag roots: map build and GP frames


def _bag(root: Path, date: str) -> RosbagSession:
    s = open_session(root, date)
    assert isinstance(s, RosbagSession), s
    return s


def _bag_root(twins: dict[str, Path], root: Path, spec: dict[str, object] | None) -> Path:
    root.mkdir()
    shutil.copy(twins["ros1"], root / f"{DATE}.bag")  # named by its session date
    if spec is not None:
        (root / SPEC_FILE).write_text(json.dumps(spec))
    return root


def test_a_bag_root_opens_by_date(nclt: NcltSession, twins: dict[str, Path], tmp_path: Path) -> None:
    root = _bag_root(twins, tmp_path / "bags", None)  # topics found by type: /ground_truth is the gt
    s = open_session(root, DATE)
    assert isinstance(s, RosbagSession) and s.topics == TOPICS and s.T_map_base is not None
    assert s.path == root / f"{DATE}.bag"
    assert isinstance(open_session(root / f"{DATE}.bag", DATE), RosbagSession)  # a single bag is a root too
    with pytest.raises(DatasetError, match=f"no bag of session 2012-01-08.*{DATE}.bag': '{DATE}'"):
        open_session(root, "2012-01-08")
    shutil.copytree(twins["mcap"], root / "run_mcap")  # not named by a date: the day of its first message
    assert _bag(root, STAMP_DAY).path == root / "run_mcap"
    shutil.copytree(twins["sqlite3"], root / "run_sqlite3")
    with pytest.raises(DatasetError, match=f"2 bags .*run_mcap.*run_sqlite3.* of session {STAMP_DAY}"):
        open_session(root, STAMP_DAY)
    assert isinstance(open_session(nclt.paths.root, DATE), NcltSession)  # an NCLT root stays one


def test_topics_from_the_spec_file_or_a_clear_error(twins: dict[str, Path], tmp_path: Path) -> None:
    root = _bag_root(twins, tmp_path / "spec", {"points": POINTS, "odom": ODOM, "gt": ODOM,
                                                 "T_base_lidar": [0, 0, 1.0, 0, 0, 0]})
    s = _bag(root, DATE)  # the odometry as ground truth, the lidar 1 m up: as the file says
    assert s.topics.gt == ODOM and s.T_map_base is not None
    np.testing.assert_allclose(s.T_map_base, s.T_odom_base)
    assert s.topics.T_base_lidar is not None
    np.testing.assert_allclose(s.topics.T_base_lidar, make_transform(euler_to_matrix(0, 0, 0), np.array([0, 0, 1.0])))
    (root / SPEC_FILE).write_text(json.dumps({"points": POINTS}))
    with pytest.raises(ConfigError, match=f"{SPEC_FILE}: expected .*found"):
        open_session(root, DATE)
    (root / SPEC_FILE).unlink()
    assert _bag(root, DATE).topics == TOPICS  # without the file: found by type and name


def test_ambiguous_topics_ask_for_the_spec_file(nclt: NcltSession, tmp_path: Path) -> None:
    root = tmp_path / "amb"
    root.mkdir()
    write_twin(nclt, root / f"{DATE}.bag", "ros1", names=(POINTS, ODOM, "/odometry/filtered"))
    with pytest.raises(ConfigError, match=r"cannot tell the ground-truth pose topic \(candidates \[\]; .*"
                                          f"{SPEC_FILE}"):
        open_session(root, DATE)
    (root / SPEC_FILE).write_text(json.dumps({"points": POINTS, "odom": ODOM, "gt": "/odometry/filtered"}))
    assert _bag(root, DATE).topics == BagTopics(POINTS, ODOM, "/odometry/filtered")


def test_map_build_and_gp_frames_from_a_bag_root_equal_the_nclt_ones(nclt: NcltSession, twins: dict[str, Path],
                                                                      tmp_path: Path) -> None:
    from services.bev.config import BevConfig
    from services.gp.dataset import _render_session
    from services.map.__main__ import build_map

    bags = _bag_root(twins, tmp_path / "bags", None)
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"name": "bag", "train": [DATE], "test": []}))
    cfg = NdtMapConfig(resolutions=[10.0], min_travel_m=0.0)  # the handmade points are sparse
    a, b = build_map(nclt.paths.root, str(split), cfg, progress=False), build_map(bags, str(split), cfg, False)
    assert b.world_id == f"bags:{a.world_id.split(':')[1]}"
    for la, lb in zip(a.levels, b.levels, strict=True):
        assert len(la) > 0
        np.testing.assert_allclose(lb.means, la.means, atol=1e-9)
        np.testing.assert_allclose(lb.covs, la.covs, atol=1e-9)
    np.testing.assert_allclose(b.explored_positions, a.explored_positions, atol=1e-12)
    bev = BevConfig()
    fa, fb = _render_session(nclt.paths.root, DATE, bev, 2, None), _render_session(bags, DATE, bev, 2, None)
    assert fa.images.any()
    np.testing.assert_array_equal(fb.images, fa.images)
    np.testing.assert_allclose(fb.T_map_base, fa.T_map_base, atol=1e-12)
    np.testing.assert_array_equal(fb.stamps_ns, fa.stamps_ns)


def test_scans_outside_or_in_a_gap_of_the_odometry_are_dropped_and_counted(nclt: NcltSession, tmp_path: Path) -> None:
    o = nclt.odometry
    t = o.stamps_ns
    s = nclt.stamps_ns
    drop = (t < s[2] - 20_000_000) | ((t > s[5] + 50_000_000) & (t < s[7] + 50_000_000))
    keep = ~drop
    cut = dataclasses.replace(nclt, odometry=dataclasses.replace(o, stamps_ns=t[keep], T=o.T[keep],
                                                                 cov=None if o.cov is None else o.cov[keep]))
    p = write_twin(cut, tmp_path / "cut.bag", "ros1")
    b = RosbagSession(p, TOPICS, max_gap_s=0.3)  # the cut is 0.4 s long
    assert b.skipped["scans_outside_odometry"] == 2  # scans 0 and 1 come before the first odometry
    assert b.skipped["scans_in_odometry_gap"] == 2  # scans 6 and 7 (5 is before the cut, 8 after it)
    np.testing.assert_array_equal(b.stamps_ns, nclt.stamps_ns[[2, 3, 4, 5, 8, 9, 10, 11]])
    np.testing.assert_array_equal(b.scan(4).points_base, nclt.scan(8).points_base)


def test_a_cloud_without_a_finite_point_is_an_error_not_an_empty_scan() -> None:
    with pytest.raises(DatasetError, match=r"c\.bag: topic '/p': PointCloud2 holds no point \(width 0 x height 1\)"):
        decode_pointcloud2(_cloud([("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], b"", 0), "c.bag: topic '/p'")
    nan = np.full((2, 4), np.nan, "<f4")
    with pytest.raises(DatasetError, match=r"PointCloud2 at 1\.000000000 s has no finite point \(2 points\)"):
        decode_pointcloud2(_cloud([("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], nan.tobytes(), 2), "c.bag: topic '/p'")
