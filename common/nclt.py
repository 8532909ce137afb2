"""NCLT on-disk format: readers AND writers (the public entry; see /work/shared/NCLT_FORMAT.md).

Writers (used by the simulator) take NCLT's own frames and units: NED world, body x-fwd/y-right/z-down,
utime in µs. Readers give hyloc's: REP-103 (`map`, `odom`, `base_link` x-fwd/y-left/z-up) and integer
nanoseconds. This is the one place where utime (µs) becomes stamp_ns (`stamp_ns = utime * 1000`).

Conversions done by the reader:
- points: p' = F p with F = diag(1, -1, -1), fused into the fixed-point decode;
- poses:  T' = F T F (`common.geometry.ned_to_rep103_transform`), so heading h (NED, clockwise from
  North seen from above) becomes REP-103 yaw -h, pitch p becomes -p, roll stays;
- covariances over (x, y, z, roll, pitch, heading): the same map is linear in those six numbers,
  (x, -y, -z, roll, -pitch, -heading), so cov' = J cov J with J = diag(1, -1, -1, 1, -1, -1), exactly.

Modules: `common.nclt_io` (bytes and CSVs), `common.nclt_layout` (where files are),
`common.nclt_session` (`NcltSession`, the lazy session reader). Import from here.
"""

from __future__ import annotations

from common.nclt_io import (
    FIXED_OFFSET_M,
    FIXED_SCALE_M,
    HDL32E_ELEVATION_DEG,
    HDL32E_RING_OF_LASER,
    HITS_MAGIC,
    VELODYNE_RECORD_DTYPE,
    cov_from_upper,
    decode_velodyne_records,
    decode_velodyne_records_ned,
    encode_velodyne_records,
    iter_velodyne_hits,
    read_cov_csv,
    read_csv_rows,
    read_velodyne_sync,
    read_xyzrph_csv,
    write_cov_csv,
    write_groundtruth_csv,
    write_odometry_cov_100hz,
    write_odometry_mu_100hz,
    write_odometry_mu_relative,
    write_velodyne_hits,
    write_velodyne_sync,
)
from common.nclt_layout import SessionPaths, available_dates, find_session_paths, session_paths
from common.nclt_session import (
    J_NED_TO_REP103,
    NcltSession,
    PoseTrack,
    Scan,
    compose_relative,
    cov_ned_to_rep103,
    read_odometry_relative,
    read_pose_track,
    utime_to_ns,
    xyzrph_ned_to_T_rep103,
)

__all__ = [
    "FIXED_OFFSET_M",
    "FIXED_SCALE_M",
    "HDL32E_ELEVATION_DEG",
    "HDL32E_RING_OF_LASER",
    "HITS_MAGIC",
    "J_NED_TO_REP103",
    "VELODYNE_RECORD_DTYPE",
    "NcltSession",
    "PoseTrack",
    "Scan",
    "SessionPaths",
    "available_dates",
    "compose_relative",
    "cov_from_upper",
    "cov_ned_to_rep103",
    "decode_velodyne_records",
    "decode_velodyne_records_ned",
    "encode_velodyne_records",
    "find_session_paths",
    "iter_velodyne_hits",
    "read_cov_csv",
    "read_csv_rows",
    "read_odometry_relative",
    "read_pose_track",
    "read_velodyne_sync",
    "read_xyzrph_csv",
    "session_paths",
    "utime_to_ns",
    "write_cov_csv",
    "write_groundtruth_csv",
    "write_odometry_cov_100hz",
    "write_odometry_mu_100hz",
    "write_odometry_mu_relative",
    "write_velodyne_hits",
    "write_velodyne_sync",
    "xyzrph_ned_to_T_rep103",
]
