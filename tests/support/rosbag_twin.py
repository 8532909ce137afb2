"""Write an NCLT session as a ROS bag with rosbags itself (its twin): the same scans, odometry and ground truth.

Storages: "mcap" and "sqlite3" (ROS 2 bag directories), "ros1" (a .bag file). Topics: /velodyne_points
(sensor_msgs/PointCloud2: x, y, z float32, intensity and ring uint8, padded to point_step 16, stamped at the scan),
/odom (nav_msgs/Odometry, every 100 Hz odometry sample, with its covariance) and /ground_truth (nav_msgs/Odometry,
every ground-truth sample). Receive times equal the header stamps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.geometry import invert_transform, matrix_to_quat
from common.nclt import NcltSession

POINTS, ODOM, GT = "/velodyne_points", "/odom", "/ground_truth"
STORAGES = ("mcap", "sqlite3", "ros1")


def bag_path(out_dir: Path, storage: str, name: str = "run") -> Path:
    return out_dir / (f"{name}.bag" if storage == "ros1" else f"{name}_{storage}")


def cloud_bytes(points: np.ndarray, intensity: np.ndarray, ring: np.ndarray) -> bytes:
    """x, y, z float32 at 0, 4, 8; intensity u1 at 12; ring u1 at 13; 2 bytes of padding (point_step 16)."""
    rec = np.zeros(len(points), np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                                          "formats": ["<f4", "<f4", "<f4", "u1", "u1"],
                                          "offsets": [0, 4, 8, 12, 13], "itemsize": 16}))
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["intensity"], rec["ring"] = intensity, ring
    return rec.tobytes()


class _Msgs:
    """ROS message builders of one typestore (ROS 1 headers carry a seq)."""

    def __init__(self, ts: Any, ros1: bool) -> None:
        self.ts, self.ros1 = ts, ros1
        t = ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.PointField, self.PointCloud2 = t["sensor_msgs/msg/PointField"], t["sensor_msgs/msg/PointCloud2"]
        self.Odometry, self.Pose = t["nav_msgs/msg/Odometry"], t["geometry_msgs/msg/Pose"]
        g = "geometry_msgs/msg/"
        self.PoseCov, self.TwistCov = t[g + "PoseWithCovariance"], t[g + "TwistWithCovariance"]
        self.Twist, self.Vector3, self.Point, self.Quat = t[g + "Twist"], t[g + "Vector3"], t[g + "Point"], \
            t[g + "Quaternion"]

    def header(self, stamp_ns: int, frame: str) -> Any:
        stamp = self.Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        if self.ros1:
            return self.Header(seq=0, stamp=stamp, frame_id=frame)
        return self.Header(stamp=stamp, frame_id=frame)

    def cloud(self, stamp_ns: int, points: np.ndarray, intensity: np.ndarray, ring: np.ndarray) -> Any:
        F = self.PointField
        fields = [F(name="x", offset=0, datatype=7, count=1), F(name="y", offset=4, datatype=7, count=1),
                  F(name="z", offset=8, datatype=7, count=1), F(name="intensity", offset=12, datatype=2, count=1),
                  F(name="ring", offset=13, datatype=2, count=1)]
        data = np.frombuffer(cloud_bytes(points, intensity, ring), np.uint8)
        return self.PointCloud2(header=self.header(stamp_ns, "velodyne"), height=1, width=len(points),
                                fields=fields, is_bigendian=False, point_step=16, row_step=16 * len(points),
                                data=data, is_dense=True)

    def odometry(self, stamp_ns: int, T: np.ndarray, cov: np.ndarray | None, frame: str) -> Any:
        q = matrix_to_quat(T[:3, :3])
        pose = self.Pose(position=self.Point(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                         orientation=self.Quat(x=q[0], y=q[1], z=q[2], w=q[3]))
        zero = self.Vector3(x=0.0, y=0.0, z=0.0)
        c = np.zeros(36) if cov is None else np.asarray(cov, float).reshape(36)
        return self.Odometry(header=self.header(stamp_ns, frame), child_frame_id="base_link",
                             pose=self.PoseCov(pose=pose, covariance=c),
                             twist=self.TwistCov(twist=self.Twist(linear=zero, angular=zero), covariance=np.zeros(36)))


def write_twin(session: NcltSession, path: Path, storage: str, T_base_lidar: np.ndarray | None = None,
               names: tuple[str, str, str] = (POINTS, ODOM, GT)) -> Path:
    """Write `session` as a bag at `path` (must not exist) on topics `names` (points, odom, gt). With T_base_lidar
    the clouds are written in the lidar frame (points_lidar = T_base_lidar^-1 points_base), so a reader given
    T_base_lidar recovers base_link."""
    n_points, n_odom, n_gt = names
    from rosbags.typesys import Stores, get_typestore

    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    m = _Msgs(ts, ros1)
    items: list[tuple[int, int, str, Any]] = []  # (stamp, order, topic, message)
    odo, gt = session.odometry, session.ground_truth
    for k in range(len(odo)):
        cov = None if odo.cov is None else odo.cov[k]
        items.append((int(odo.stamps_ns[k]), 0, n_odom, m.odometry(int(odo.stamps_ns[k]), odo.T[k], cov, "odom")))
    for k in range(len(gt)):
        items.append((int(gt.stamps_ns[k]), 1, n_gt, m.odometry(int(gt.stamps_ns[k]), gt.T[k], None, "map")))
    T_lidar_base = None if T_base_lidar is None else invert_transform(T_base_lidar)
    for sc in session.iter_scans():
        p = sc.points_base if T_lidar_base is None else \
            (sc.points_base.astype(np.float64) @ T_lidar_base[:3, :3].T + T_lidar_base[:3, 3]).astype(np.float32)
        items.append((sc.stamp_ns, 2, n_points, m.cloud(sc.stamp_ns, p, sc.intensity, sc.laser_id)))
    items.sort(key=lambda it: (it[0], it[1]))
    types = {n_points: "sensor_msgs/msg/PointCloud2", n_odom: "nav_msgs/msg/Odometry", n_gt: "nav_msgs/msg/Odometry"}
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        with Writer1(path) as w1:
            conns = {t: w1.add_connection(t, ty, typestore=ts) for t, ty in types.items()}
            for stamp, _, topic, msg in items:
                w1.write(conns[topic], stamp, ts.serialize_ros1(msg, types[topic]))
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        with Writer(path, version=9, storage_plugin=plugin) as w2:
            conns = {t: w2.add_connection(t, ty, typestore=ts) for t, ty in types.items()}
            for stamp, _, topic, msg in items:
                w2.write(conns[topic], stamp, ts.serialize_cdr(msg, types[topic]))
    return path
