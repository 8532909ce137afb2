"""A ROS bag as an NCLT-like session: scans in base_link, T_odom_base and T_map_base at the scan stamps.

Read with `rosbags` (AnyReader): a ROS 1 `.bag` file, or a ROS 2 bag directory (metadata.yaml with MCAP or
SQLite3 storage). Messages used:
- points: `sensor_msgs/PointCloud2` with float32/float64/(u)int fields x, y, z (intensity and ring optional),
  any point_step, row padding and endianness; non-finite points are dropped and counted (`skipped["nan_points"]`,
  grown as scans are decoded). The cloud's frame is taken as base_link (a lidar at the robot's origin) unless a
  T_base_lidar (x y z roll pitch yaw, metres and radians, `common.geometry.euler_to_matrix` convention) is given.
  intensity is read on NCLT's 0-255 scale (clipped, rounded; 0 without the field), ring as the laser id.
- odom: `nav_msgs/Odometry`, header.stamp and pose.pose as T_odom_base (REP-103 as ROS is), covariance over
  x, y, z, roll, pitch, yaw kept unless it is zero everywhere (ROS's "unknown").
- gt (optional): `nav_msgs/Odometry`, `geometry_msgs/PoseStamped` or `PoseWithCovarianceStamped` as T_map_base.
Every stamp is the message's header.stamp in integer ns (never the bag's receive time). Odometry and ground truth
are interpolated at each scan stamp as NcltSession does (linear position, slerp); scans outside their spans or
inside a gap longer than max_gap_s are dropped and counted. Duplicated stamps keep the first message (counted).

`RosbagSession` offers what the map builder, the GP dataset and the replayer read of an `NcltSession`
(date, stamps_ns, T_odom_base, T_map_base, odometry, skipped, len, scan(i), iter_scans, duration_s).

A bag root (`--data` of `hyloc map build` / `gp train`) is one bag or a folder of bags; a bag's session date is
its name when that is YYYY-MM-DD, else the UTC date of its first message (two bags of one date: an error). Topics
come from `hyloc_bag.json` in the folder (or beside the single bag):
{"points": ..., "odom": ..., "gt": ..., "T_base_lidar": [x, y, z, roll, pitch, yaw] (optional)}; without it they
are found by type (one PointCloud2 topic; ground truth the pose topic named ground_truth, groundtruth or gt;
odometry the other Odometry topic). `open_session(root, date)` opens either kind of root.
"""

from __future__ import annotations

import datetime
import json
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError, DatasetError
from common.geometry import euler_to_matrix, make_transform, quat_to_matrix
from common.log import get_logger
from common.nclt_session import NcltSession, PoseTrack, in_long_gap

_log = get_logger("rosbag")

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
GT_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED)
SPEC_FILE = "hyloc_bag.json"
#: sensor_msgs/PointField datatype -> numpy kind and size
_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_GT_NAME = re.compile(r"(ground_?truth|groundtruth|(^|[/_])gt($|[/_]))", re.IGNORECASE)
_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}$")

F64Array = NDArray[np.float64]
Int64Array = NDArray[np.int64]


@dataclass(frozen=True)
class BagTopics:
    """Which topics hold the scans, the odometry and (optionally) the ground truth, and where the lidar sits:
    T_base_lidar (4, 4) or None (the cloud is in base_link)."""

    points: str
    odom: str
    gt: str | None = None
    T_base_lidar: F64Array | None = field(default=None, compare=False)


def pose6_to_matrix(xyzrpy: list[float] | tuple[float, ...], where: str) -> F64Array:
    """x y z roll pitch yaw (m, rad) -> (4, 4); ConfigError naming `where` unless 6 finite numbers."""
    v = np.asarray(xyzrpy, float).reshape(-1)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{where}: expected 6 finite numbers x y z roll pitch yaw, found {list(xyzrpy)!r}")
    return make_transform(euler_to_matrix(v[3], v[4], v[5]), v[:3])


@dataclass(frozen=True, eq=False)
class BagScan:
    """One decoded PointCloud2: points_base (N, 3) float32 m in base_link, intensity (N,) u8, laser_id (N,) u8,
    n_nan the non-finite points dropped; T_odom_base (4, 4) and T_map_base (4, 4) or None at stamp_ns."""

    index: int
    stamp_ns: int
    points_base: NDArray[np.float32]
    intensity: NDArray[np.uint8]
    laser_id: NDArray[np.uint8]
    n_nan: int
    T_odom_base: F64Array
    T_map_base: F64Array | None


# ------------------------------------------------------------------------------------ PointCloud2


def _field_view(msg: Any, name: str, where: str) -> tuple[str, int] | None:
    """(numpy dtype string, byte offset) of field `name`, None when absent; DatasetError when unusable."""
    for f in msg.fields:
        if f.name != name:
            continue
        kind = _FIELD_DTYPES.get(int(f.datatype))
        if kind is None:
            raise DatasetError(f"{where}: field {name!r} has datatype {f.datatype}, expected one of "
                               f"{sorted(_FIELD_DTYPES)} (sensor_msgs/PointField INT8..FLOAT64)")
        if int(f.count) > 1:
            raise DatasetError(f"{where}: field {name!r} has count {f.count}, expected 1")
        size = int(kind[1])
        if int(f.offset) + size > int(msg.point_step):
            raise DatasetError(f"{where}: field {name!r} at offset {f.offset} ({size} bytes) lies beyond "
                               f"point_step {msg.point_step}")
        return (">" if msg.is_bigendian else "<") + kind, int(f.offset)
    return None


def decode_pointcloud2(msg: Any, where: str, T_base_lidar: F64Array | None = None
                       ) -> tuple[NDArray[np.float32], NDArray[np.uint8], NDArray[np.uint8], int]:
    """A sensor_msgs/PointCloud2 -> points (N, 3) float32 in base_link, intensity (N,) u8, ring (N,) u8 and the
    number of non-finite points dropped. Vectorised: one structured view of the bytes, no per-point loop.
    DatasetError naming `where` (bag and topic) and the field when the layout is unusable."""
    present = [f.name for f in msg.fields]
    xyz = []
    for name in ("x", "y", "z"):
        v = _field_view(msg, name, where)
        if v is None:
            raise DatasetError(f"{where}: PointCloud2 has no field {name!r} (expected x, y, z; found {present})")
        xyz.append(v)
    opt = {name: _field_view(msg, name, where) for name in ("intensity", "ring")}
    n, step, row = int(msg.width) * int(msg.height), int(msg.point_step), int(msg.row_step)
    data = np.frombuffer(msg.data, np.uint8)
    if n == 0:  # an empty scan is never passed on as if it were one (DESIGN §3)
        raise DatasetError(f"{where}: PointCloud2 holds no point (width {msg.width} x height {msg.height})")
    if row < int(msg.width) * step or data.size < row * int(msg.height):
        raise DatasetError(f"{where}: PointCloud2 layout: width {msg.width} x height {msg.height} points of "
                           f"point_step {step}, row_step {row} need {row * int(msg.height)} bytes, found {data.size}")
    # rows may be padded beyond width * point_step: keep each row's points only
    data = data[: row * int(msg.height)].reshape(int(msg.height), row)[:, : int(msg.width) * step].reshape(-1)
    names = ["x", "y", "z"] + [k for k, v in opt.items() if v is not None]
    views = xyz + [v for v in opt.values() if v is not None]
    dt = np.dtype({"names": names, "formats": [d for d, _ in views], "offsets": [o for _, o in views],
                   "itemsize": step})
    rec = data.view(dt)
    p = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    ok = np.all(np.isfinite(p), axis=1)
    if not np.any(ok):
        raise DatasetError(f"{where}: PointCloud2 at {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d} s has "
                           f"no finite point ({n} points)")
    p = p[ok]
    if T_base_lidar is not None:
        R = T_base_lidar[:3, :3]  # by columns: measured ~3x faster than a (N, 3) @ (3, 3) BLAS call here
        p = p[:, :1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:] * R[:, 2] + T_base_lidar[:3, 3]
    inten = np.zeros(len(p), np.uint8)
    if opt["intensity"] is not None:
        vi = np.nan_to_num(rec["intensity"][ok].astype(np.float64), nan=0.0)
        inten = np.clip(np.rint(vi), 0, 255).astype(np.uint8)
    ring = np.zeros(len(p), np.uint8)
    if opt["ring"] is not None:
        ring = np.clip(rec["ring"][ok], 0, 255).astype(np.uint8)
    return p.astype(np.float32), inten, ring, int(np.count_nonzero(~ok))


# ------------------------------------------------------------------------------------ poses


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose_of(msg: Any, msgtype: str) -> tuple[Any, NDArray[np.float64] | None]:
    """(geometry_msgs/Pose, covariance (36,) or None) of an Odometry / PoseStamped / PoseWithCovarianceStamped."""
    if msgtype == POSE_STAMPED:
        return msg.pose, None
    return msg.pose.pose, np.asarray(msg.pose.covariance, float)


def _track(rows: list[tuple[int, Any, NDArray[np.float64] | None]], frame_id: str, source: Path,
           what: str, skipped: dict[str, int]) -> PoseTrack:
    """Sorted, de-duplicated PoseTrack of (stamp_ns, Pose, cov (36,) | None) rows; cov None if zero everywhere."""
    stamps = np.array([r[0] for r in rows], np.int64)
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    keep = np.concatenate([[True], np.diff(stamps) > 0])
    skipped[f"{what}_duplicate_stamps"] = int(np.count_nonzero(~keep))
    idx = order[keep]
    pos = np.array([[rows[i][1].position.x, rows[i][1].position.y, rows[i][1].position.z] for i in idx], float)
    q = np.array([[rows[i][1].orientation.x, rows[i][1].orientation.y, rows[i][1].orientation.z,
                   rows[i][1].orientation.w] for i in idx], float)
    finite = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(q), axis=1) & (np.linalg.norm(q, axis=1) > 0)
    skipped[f"{what}_invalid_poses"] = int(np.count_nonzero(~finite))
    if not np.any(finite):
        raise DatasetError(f"{source}: {what}: no valid (finite, non-zero quaternion) pose among {len(rows)}")
    cov = None
    covs = [rows[i][2] for i in idx]
    if all(c is not None for c in covs):
        C = np.stack([np.asarray(c) for c in covs]).reshape(-1, 6, 6)[finite]
        cov = C if np.any(C) else None  # all zeros: ROS's "covariance unknown"
    return PoseTrack(stamps_ns=stamps[finite], T=make_transform(quat_to_matrix(q[finite]), pos[finite]),
                     frame_id=frame_id, child_frame_id="base_link", source=source, cov=cov)


# ------------------------------------------------------------------------------------ the session


def _reader(path: Path) -> Any:
    """An open rosbags AnyReader (ROS 1 file or ROS 2 directory); DatasetError naming the bag otherwise."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise DatasetError(f"{path}: bag not found")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise DatasetError(f"{path}: not a ROS 2 bag (a ROS 2 bag is a directory with metadata.yaml)")
    if path.is_file() and path.suffix != ".bag":
        raise DatasetError(f"{path}: expected a ROS 1 .bag file or a ROS 2 bag directory (with metadata.yaml); "
                           f"a bare {path.suffix or 'extensionless'} file is not readable as a bag")
    store = Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE
    try:
        reader = AnyReader([path], default_typestore=get_typestore(store))
        reader.open()
    except Exception as e:  # rosbags raises its own reader errors, FileNotFoundError, yaml errors ...
        raise DatasetError(f"{path}: cannot open the bag: {e}") from e
    return reader


class RosbagSession:
    """One bag's scans, odometry and ground truth, lazily: poses in memory, points decoded per `scan(i)`.

    Attributes (K = kept scans): path, date, topics, stamps_ns (K,) int64, T_odom_base (K, 4, 4),
    T_map_base (K, 4, 4) or None without a gt topic, odometry (PoseTrack odom <- base_link), ground_truth
    (PoseTrack map <- base_link or None), skipped (counts of what was dropped).
    """

    def __init__(self, path: str | os.PathLike[str], topics: BagTopics, *, date: str | None = None,
                 max_gap_s: float | None = 1.0) -> None:
        self.path = Path(path)
        self.topics = topics
        self._reader = _reader(self.path)
        r = self._reader
        by_topic: dict[str, list[Any]] = {}
        for c in r.connections:
            by_topic.setdefault(c.topic, []).append(c)
        found = {t: cs[0].msgtype for t, cs in by_topic.items()}
        wanted: list[tuple[str, tuple[str, ...]]] = [(topics.points, (POINTCLOUD2,)), (topics.odom, (ODOMETRY,))]
        if topics.gt is not None:
            wanted.append((topics.gt, GT_TYPES))
        for topic, types in wanted:
            if topic not in found:
                raise DatasetError(f"{self.path}: no topic {topic!r} (topics: {found})")
            if found[topic] not in types:
                raise DatasetError(f"{self.path}: topic {topic!r} is {found[topic]}, expected {' or '.join(types)}")
        self._points_conns = by_topic[topics.points]
        self.skipped: dict[str, int] = {}
        odom_rows, gt_rows, log_t, scan_t = self._read_index(by_topic)
        self.odometry = self._need_track(odom_rows, "odom", topics.odom, "odometry")
        self.ground_truth = (None if topics.gt is None else
                             self._need_track(gt_rows, "map", topics.gt, "ground_truth"))
        if not scan_t:
            raise DatasetError(f"{self.path}: topic {topics.points!r} holds no message")
        self._log_t = np.array(log_t, np.int64)  # bag order: receive time of every cloud
        # rank among clouds of the same receive time: how many to skip after seeking to that time
        self._rank = _ranks(self._log_t)
        stamps = np.array(scan_t, np.int64)
        order = np.argsort(stamps, kind="stable")
        uniq = np.concatenate([[True], np.diff(stamps[order]) > 0])
        self.skipped["scans_duplicate_stamps"] = int(np.count_nonzero(~uniq))
        order = order[uniq]
        keep = np.ones(len(order), bool)
        tracks = [("odometry", self.odometry)] + ([] if self.ground_truth is None else
                                                 [("ground_truth", self.ground_truth)])
        for name, track in tracks:
            s = stamps[order]
            inside = track.covers(s)
            self.skipped[f"scans_outside_{name}"] = int(np.count_nonzero(keep & ~inside))
            keep &= inside
            gap = keep & in_long_gap(track.stamps_ns, s, max_gap_s)  # NcltSession's rule
            self.skipped[f"scans_in_{name}_gap"] = int(np.count_nonzero(gap))
            keep &= ~gap
        if not np.any(keep):
            raise DatasetError(f"{self.path}: none of {len(scan_t)} clouds on {topics.points!r} lies inside the "
                               f"odometry{'' if self.ground_truth is None else ' and ground-truth'} spans "
                               f"(skipped: {self.skipped})")
        self._pos = order[keep]  # bag position of each kept scan
        self.stamps_ns: Int64Array = stamps[self._pos]
        self.T_odom_base: F64Array = self.odometry.interpolate(self.stamps_ns)
        self.T_map_base: F64Array | None = (None if self.ground_truth is None else
                                            self.ground_truth.interpolate(self.stamps_ns))
        self.skipped["nan_points"] = 0
        self.date = date if date is not None else session_date(self.path, int(r.start_time))
        self._cursor: tuple[Iterator[Any], int] | None = None  # (bag-order generator, next bag position)
        if any(self.skipped.values()):
            _log.info("bag %s: dropped %s", self.path, {k: v for k, v in self.skipped.items() if v})

    def _read_index(self, by_topic: dict[str, list[Any]]
                    ) -> tuple[list[Any], list[Any], list[int], list[int]]:
        """One pass over the bag: every pose message decoded, every cloud's header stamp and receive time."""
        t = self.topics
        conns = [c for topic in {t.points, t.odom, t.gt} if topic is not None for c in by_topic[topic]]
        odom_rows: list[Any] = []
        gt_rows: list[Any] = []
        log_t: list[int] = []
        scan_t: list[int] = []
        for c, ts, raw in self._messages(conns):
            msg = self._deserialize(raw, c)
            if c.topic == t.points:
                log_t.append(int(ts))
                scan_t.append(_stamp_ns(msg.header))
            # one topic may serve as odometry and ground truth (a simulator's perfect odometry)
            if c.topic == t.odom:
                odom_rows.append((_stamp_ns(msg.header), *_pose_of(msg, c.msgtype)))
            if c.topic == t.gt:
                gt_rows.append((_stamp_ns(msg.header), *_pose_of(msg, c.msgtype)))
        return odom_rows, gt_rows, log_t, scan_t

    def _messages(self, conns: list[Any], start: int | None = None) -> Iterator[tuple[Any, int, bytes]]:
        """The reader's (connection, receive time ns, raw bytes) in bag order from `start`; DatasetError naming the
        bag and topics where the bag is damaged (rosbags raises its own reader errors mid-file, after open)."""
        it = iter(self._reader.messages(connections=conns, start=start))
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as e:
                names = sorted({c.topic for c in conns})
                raise DatasetError(f"{self.path}: cannot read the messages of {names} (a damaged bag?): "
                                   f"{type(e).__name__}: {e}") from e
            yield item

    def _deserialize(self, raw: bytes, conn: Any) -> Any:
        try:
            return self._reader.deserialize(raw, conn.msgtype)
        except Exception as e:  # a truncated or mistyped message
            raise DatasetError(f"{self.path}: topic {conn.topic!r}: cannot decode a {conn.msgtype}: {e}") from e

    def _need_track(self, rows: list[Any], frame: str, topic: str, what: str) -> PoseTrack:
        if not rows:
            raise DatasetError(f"{self.path}: topic {topic!r} ({what}) holds no message")
        return _track(rows, frame, self.path, what, self.skipped)

    # ------------------------------------------------------------------ scans

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def _raw_at(self, pos: int) -> tuple[Any, bytes]:
        """The cloud at bag position `pos`: read on from the open cursor when it is just ahead (replay, map
        building), else seek by receive time (a kidnap, a loop) and skip the earlier ones of that time."""
        cur = self._cursor
        if cur is None or pos < cur[1] or pos - cur[1] > 32:
            gen = self._messages(self._points_conns, start=int(self._log_t[pos]))
            cur = (gen, pos - int(self._rank[pos]))
        gen, at = cur
        try:
            while True:
                c, _, raw = next(gen)
                at += 1
                if at - 1 == pos:
                    break
        except StopIteration:
            raise DatasetError(f"{self.path}: cloud {pos} on {self.topics.points!r} vanished from the bag") from None
        self._cursor = (gen, at)
        return c, raw

    def scan(self, i: int) -> BagScan:
        """Decode kept scan i (0 <= i < len). IndexError outside; DatasetError on an unusable cloud."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"scan index {i} outside 0..{n - 1} of bag {self.path}")
        i %= n
        c, raw = self._raw_at(int(self._pos[i]))
        msg = self._deserialize(raw, c)
        pts, inten, ring, n_nan = decode_pointcloud2(msg, f"{self.path}: topic {self.topics.points!r}",
                                                     self.topics.T_base_lidar)
        self.skipped["nan_points"] += n_nan
        return BagScan(index=i, stamp_ns=int(self.stamps_ns[i]), points_base=pts, intensity=inten, laser_id=ring,
                       n_nan=n_nan, T_odom_base=self.T_odom_base[i],
                       T_map_base=None if self.T_map_base is None else self.T_map_base[i])

    def iter_scans(self, start: int = 0, stop: int | None = None) -> Iterator[BagScan]:
        """Decode scans start..stop-1 one at a time (never all in memory)."""
        for i in range(start, len(self) if stop is None else min(stop, len(self))):
            yield self.scan(i)

    def __iter__(self) -> Iterator[BagScan]:
        return self.iter_scans()

    def index_at(self, stamp_ns: int) -> int:
        """Index of the last kept scan with stamp <= stamp_ns (0 if before the first)."""
        return max(int(np.searchsorted(self.stamps_ns, stamp_ns, side="right")) - 1, 0)

    @property
    def duration_s(self) -> float:
        return float(self.stamps_ns[-1] - self.stamps_ns[0]) / 1e9

    def close(self) -> None:
        self._cursor = None
        self._reader.close()

    def __enter__(self) -> RosbagSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class GroundTruthBag(RosbagSession):
    """A RosbagSession that has a ground-truth topic (what map building and GP training read)."""

    T_map_base: F64Array
    ground_truth: PoseTrack

    def __init__(self, path: str | os.PathLike[str], topics: BagTopics, *, date: str | None = None,
                 max_gap_s: float | None = 1.0) -> None:
        if topics.gt is None:
            raise ConfigError(f"{path}: a ground-truth topic is needed here (map building, GP training)")
        super().__init__(path, topics, date=date, max_gap_s=max_gap_s)


def _ranks(log_t: Int64Array) -> Int64Array:
    """For each position of a non-decreasing sequence, how many earlier positions hold the same value."""
    return np.arange(len(log_t), dtype=np.int64) - np.searchsorted(log_t, log_t, side="left")


def session_date(path: Path, start_ns: int | None) -> str:
    """A bag's session date: its name when that is YYYY-MM-DD (`2024-05-01.bag`, `2024-05-01/`), else the UTC
    date of its first message (`start_ns`, the bag's start time; None: read it from the bag)."""
    stem = path.name[:-4] if path.name.endswith(".bag") else path.name
    if _DATE.match(stem):
        return stem
    if start_ns is None:
        r = _reader(path)
        try:
            start_ns = int(r.start_time)
        finally:
            r.close()
    return datetime.datetime.fromtimestamp(start_ns / 1e9, datetime.UTC).date().isoformat()


# ------------------------------------------------------------------------------------ bag roots


def is_bag(path: Path) -> bool:
    """A ROS 1 .bag file or a ROS 2 bag directory (metadata.yaml)."""
    return (path.is_file() and path.suffix == ".bag") or (path.is_dir() and (path / "metadata.yaml").is_file())


def bags_in(root: Path) -> list[Path]:
    """The bags of a bag root: the root itself when it is a bag, else the bags directly inside it, sorted."""
    if is_bag(root):
        return [root]
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if is_bag(p))


def is_bag_root(root: str | os.PathLike[str]) -> bool:
    """Whether `root` is a bag or a folder of bags (not an NCLT root)."""
    r = Path(root)
    return bool(bags_in(r)) or (r.is_dir() and (r / SPEC_FILE).is_file())


def _spec_file(root: Path) -> Path:
    return (root if root.is_dir() and not is_bag(root) else root.parent) / SPEC_FILE


def read_topics(root: Path, bag: Path) -> BagTopics:
    """Topics of `bag` in bag root `root`: from hyloc_bag.json when present, else found by message type."""
    spec = _spec_file(root)
    if spec.is_file():
        try:
            obj = json.loads(spec.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"{spec}: cannot read the bag topics: {e}") from e
        if not isinstance(obj, dict) or not all(isinstance(obj.get(k), str) for k in ("points", "odom", "gt")):
            raise ConfigError(f"{spec}: expected {{\"points\": str, \"odom\": str, \"gt\": str, "
                              f"\"T_base_lidar\": [x, y, z, roll, pitch, yaw] (optional)}}, found {obj!r}")
        xyzrpy = obj.get("T_base_lidar")
        return BagTopics(obj["points"], obj["odom"], obj["gt"],
                         None if xyzrpy is None else pose6_to_matrix(xyzrpy, f"{spec}: T_base_lidar"))
    return detect_topics(bag)


def detect_topics(bag: Path) -> BagTopics:
    """Topics found by type: the one PointCloud2; ground truth the one pose topic named ground_truth / groundtruth
    / gt; odometry the one other Odometry topic. ConfigError listing the candidates when that is ambiguous."""
    r = _reader(bag)
    try:
        types = {c.topic: c.msgtype for c in r.connections}
    finally:
        r.close()
    clouds = [t for t, m in types.items() if m == POINTCLOUD2]
    gts = [t for t, m in types.items() if m in GT_TYPES and _GT_NAME.search(t)]
    odoms = [t for t, m in types.items() if m == ODOMETRY and t not in gts]
    for what, cands in (("PointCloud2", clouds), ("ground-truth pose", gts), ("odometry", odoms)):
        if len(cands) != 1:
            raise ConfigError(f"{bag}: cannot tell the {what} topic (candidates {cands}; topics {types}); write "
                              f"{_spec_file(bag)} as {{\"points\": ..., \"odom\": ..., \"gt\": ...}}")
    return BagTopics(clouds[0], odoms[0], gts[0])


def open_bag_session(root: str | os.PathLike[str], date: str) -> GroundTruthBag:
    """Session `date` of bag root `root` with its ground truth (map building, GP training need it)."""
    r = Path(root)
    bags = bags_in(r)
    if not bags:
        raise DatasetError(f"{r}: no ROS bag (a .bag file or a ROS 2 directory with metadata.yaml)")
    dates = {b: session_date(b, None) for b in bags}
    match = [b for b, d in dates.items() if d == date]
    if len(match) != 1:
        what = "no bag" if not match else f"{len(match)} bags ({[str(b) for b in match]})"
        raise DatasetError(f"{r}: {what} of session {date} (bags and their dates: "
                           f"{ {str(b): d for b, d in dates.items()} }; a bag's date is its name YYYY-MM-DD, else "
                           f"the UTC day of its first message)")
    return GroundTruthBag(match[0], read_topics(r, match[0]), date=date)


def open_session(root: str | os.PathLike[str], date: str) -> NcltSession | GroundTruthBag:
    """Session `date` of a dataset root: a bag root (see the module docstring) or an NCLT root."""
    if is_bag_root(root):
        return open_bag_session(root, date)
    return NcltSession.open(root, date)
