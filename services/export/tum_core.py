"""The TUM exporter's pure core: the poses of one key of a recording as a TUM trajectory
(`stamp_s x y z qx qy qz qw` per line, the format evo and the TUM RGB-D tools read)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.errors import DecodeError
from common.geometry import Pose
from common.key_decode import decode_on_key
from common.messages import (
    Message,
    Odometry,
    PoseEstimate,
    PoseSeed,
    PoseStamped,
    Transform,
    parse_encoding,
)
from common.recording import RecordedMessage

#: the schemas a trajectory can be taken from, and which pose of each
POSE_SCHEMAS = ("PoseEstimate", "PoseStamped", "PoseSeed", "Odometry", "Transform")


@dataclass
class Trajectory:
    """stamps_ns (N,) int64, positions (N, 3) m, quaternions (N, 4) x, y, z, w; in the message's frame."""

    stamps_ns: NDArray[np.int64]
    positions: NDArray[np.float64]
    quaternions: NDArray[np.float64]


@dataclass
class TumStats:
    poses: int = 0
    without_pose: int = 0  # estimates while initialising: there is no pose, none is invented
    bad: int = 0
    other_schema: int = 0  # messages without a pose (e.g. --key bev) or not hyloc's msgpack
    first_error: str = ""
    schemas: set[str] = field(default_factory=set)


def stamped_pose(msg: Message) -> tuple[int, Pose] | None:
    """(stamp_ns, pose) of a pose-carrying message; estimates and seeds at the stamp of their scan; None for an
    estimate without a pose (initialising). TypeError for a schema without a pose."""
    if isinstance(msg, PoseEstimate):
        return None if msg.T_map_base is None else (msg.source_stamp_ns, msg.T_map_base)
    if isinstance(msg, PoseStamped):
        return msg.stamp_ns, msg.T_map_base
    if isinstance(msg, PoseSeed):
        return msg.source_stamp_ns, Pose(msg.position, msg.quaternion)
    if isinstance(msg, Odometry):
        return msg.stamp_ns, msg.T_odom_base
    if isinstance(msg, Transform):
        return msg.stamp_ns, msg.T_map_odom
    raise TypeError(f"{msg.SCHEMA}: expected one of {', '.join(POSE_SCHEMAS)}")


def trajectory(records: Iterable[RecordedMessage], stats: TumStats) -> Trajectory:
    """The poses of `records` (one key's messages), sorted by stamp; payloads that do not decode as the key's
    message (garbage, another schema) are counted in `stats`."""
    stamps: list[int] = []
    rows: list[NDArray[np.float64]] = []
    for rec in records:
        if parse_encoding(rec.encoding) is None:
            stats.other_schema += 1
            continue
        try:
            msg = decode_on_key(rec.key, rec.payload)
        except DecodeError as e:
            stats.bad += 1
            stats.first_error = stats.first_error or str(e)
            continue
        stats.schemas.add(msg.SCHEMA)
        if msg.SCHEMA not in POSE_SCHEMAS:
            stats.other_schema += 1
            continue
        sp = stamped_pose(msg)
        if sp is None:
            stats.without_pose += 1
            continue
        stamps.append(sp[0])
        rows.append(np.concatenate([sp[1].position, sp[1].quaternion]))
    stats.poses = len(stamps)
    order = np.argsort(np.asarray(stamps, np.int64), kind="stable")
    st = np.asarray(stamps, np.int64)[order]
    data = np.asarray(rows, np.float64).reshape(-1, 7)[order]
    return Trajectory(st, data[:, :3], data[:, 3:])


def tum_text(traj: Trajectory) -> str:
    """One line per pose: the stamp in seconds written exactly from the integer nanoseconds, position to the
    nanometre and quaternion to 1e-9."""
    lines = [f"{t // 1_000_000_000}.{t % 1_000_000_000:09d} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
             f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"
             for t, p, q in zip(traj.stamps_ns.tolist(), traj.positions, traj.quaternions, strict=True)]
    return "".join(line + "\n" for line in lines)
