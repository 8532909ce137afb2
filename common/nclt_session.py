"""A lazy reader of one NCLT session, in REP-103 frames and nanosecond stamps.

`NcltSession.open(root, date)` finds the files (any layout of NCLT_FORMAT.md, see `common.nclt_layout`),
lists the scans (names only: a session holds ~28k scans, which are decoded one at a time by `scan(i)`),
and reads the ground truth and the 100 Hz odometry, which it interpolates at every scan stamp.

What it drops, always counted in `session.skipped` (never silently):
- `ground_truth_nan_rows`, `odometry_nan_rows`: CSV rows with a NaN/inf value (the real 2012-01-08 ground
  truth starts with NaN rows). Rows are checked for order on the file as written, NaN rows included;
- `scans_outside_ground_truth`: scans before the first or after the last valid ground-truth row (ground
  truth is never sampled at scan times; it is interpolated, never extrapolated);
- `scans_in_ground_truth_gap`: scans inside a gap between valid ground-truth rows longer than
  `max_gap_s` (a run of NaN rows), where interpolation would invent a straight path;
- `scans_outside_odometry`, `scans_in_odometry_gap`: the same two rules for the 100 Hz odometry (each
  scan is counted once, under the first rule that drops it, in this order).

What it refuses (DatasetError naming the file): a missing or empty velodyne_sync folder, a `.bin` name that
is not an integer utime, a missing ground-truth or odometry_mu_100hz file, a malformed CSV (column count,
non-numeric value), duplicated or decreasing utimes, odometry_cov_100hz rows that do not match
odometry_mu_100hz, no scan left after the drops; a scan file that is empty or not a multiple of 8 bytes
(raised by `scan(i)` for that scan only).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common.errors import DatasetError
from common.geometry import interpolate_transforms, xyzrph_to_matrix
from common.log import get_logger
from common.nclt_io import check_strictly_increasing, read_cov_csv, read_velodyne_sync, read_xyzrph_csv
from common.nclt_layout import SessionPaths, find_session_paths, session_dir_candidates

_log = get_logger("nclt")

NS_PER_US = 1000
#: Jacobian of (x, y, z, roll, pitch, heading) NED -> REP-103 (x, -y, -z, roll, -pitch, -yaw).
J_NED_TO_REP103 = np.array([1.0, -1.0, -1.0, 1.0, -1.0, -1.0])

Int64Array = NDArray[np.int64]
F64Array = NDArray[np.float64]


def utime_to_ns(utime: Int64Array | int) -> Int64Array:
    """NCLT utime (µs since the Unix epoch) -> int64 nanoseconds. The only µs -> ns conversion."""
    return np.asarray(utime, dtype=np.int64) * NS_PER_US


def xyzrph_ned_to_T_rep103(xyzrph: F64Array) -> F64Array:
    """(M, 6) NCLT x, y, z, roll, pitch, heading between z-down frames -> (M, 4, 4) REP-103 poses F·T·F.

    Computed as the pose of (x, -y, -z, roll, -pitch, -heading), which equals F·T·F exactly
    (F Rz(h) F = Rz(-h), F Ry(p) F = Ry(-p), F Rx(r) F = Rx(r)) and skips two 4x4 products per row
    (tests check it against `ned_to_rep103_transform`)."""
    return xyzrph_to_matrix(np.asarray(xyzrph, float) * J_NED_TO_REP103)


def cov_ned_to_rep103(cov: F64Array) -> F64Array:
    """(..., 6, 6) covariance over NED (x, y, z, roll, pitch, heading) -> REP-103 (x, y, z, roll, pitch,
    yaw): cov' = J cov J, J = diag(1, -1, -1, 1, -1, -1) (exact: the map between the two is linear)."""
    return np.asarray(cov, float) * np.multiply.outer(J_NED_TO_REP103, J_NED_TO_REP103)


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """Time-stamped poses `T_<frame_id>_<child_frame_id>` in REP-103.

    stamps_ns (M,) int64 strictly increasing; T (M, 4, 4) float64; cov (M, 6, 6) over x, y, z, roll,
    pitch, yaw (REP-103 axes) or None; source the file they came from.
    """

    stamps_ns: Int64Array
    T: F64Array
    frame_id: str
    child_frame_id: str
    source: Path
    cov: F64Array | None = None

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def covers(self, stamps_ns: Int64Array) -> NDArray[np.bool_]:
        """Mask of stamps within [first, last] sample (where `interpolate` is defined)."""
        s = np.asarray(stamps_ns)
        return (s >= self.stamps_ns[0]) & (s <= self.stamps_ns[-1])

    def interpolate(self, stamps_ns: Int64Array) -> F64Array:
        """(K, 4, 4) poses at stamps within the span: linear position, slerp rotation (ValueError outside)."""
        return interpolate_transforms(np.asarray(stamps_ns, dtype=np.int64), self.stamps_ns, self.T)

    def interpolate_cov(self, stamps_ns: Int64Array) -> F64Array:
        """(K, 6, 6) covariances at stamps within the span, element-wise linear (a convex combination
        of covariances, so still positive semi-definite). DatasetError when the track has none."""
        if self.cov is None:
            raise DatasetError(f"{self.source}: no covariance file for this track")
        s = np.asarray(stamps_ns, dtype=np.int64)
        if np.any(~self.covers(s)):
            raise ValueError("interpolate_cov: query time outside the sample span")
        t = self.stamps_ns
        if len(t) == 1:
            return np.repeat(self.cov[:1], len(s), axis=0)
        i = np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 2)
        w = ((s - t[i]).astype(float) / (t[i + 1] - t[i]).astype(float))[:, None, None]
        return self.cov[i] * (1.0 - w) + self.cov[i + 1] * w


@dataclass(frozen=True, eq=False)
class Scan:
    """One decoded velodyne_sync scan with the poses interpolated at its stamp (REP-103).

    points_base (N, 3) float32 metres in base_link (x fwd, y left, z up), motion-compensated as stored;
    intensity (N,) uint8; laser_id (N,) uint8 (NCLT's laser byte, 0-31); T_map_base and T_odom_base
    (4, 4) float64 at stamp_ns; index is the position in the session's kept scans.
    """

    index: int
    stamp_ns: int
    utime: int
    path: Path
    points_base: NDArray[np.float32]
    intensity: NDArray[np.uint8]
    laser_id: NDArray[np.uint8]
    T_map_base: F64Array
    T_odom_base: F64Array


def _finite_rows(values: F64Array) -> NDArray[np.bool_]:
    return np.all(np.isfinite(values.reshape(values.shape[0], -1)), axis=1)


def read_pose_track(path: Path, frame_id: str, cov_path: Path | None = None
                    ) -> tuple[PoseTrack, int]:
    """Read an absolute pose CSV (+ optional covariance CSV with the same rows) as a REP-103 PoseTrack.

    Returns (track, number of dropped non-finite rows). DatasetError on order, shape or row mismatch, or
    when no valid row is left.
    """
    utime, xyzrph = read_xyzrph_csv(path)
    check_strictly_increasing(path, utime)
    keep = _finite_rows(xyzrph)
    cov = None
    if cov_path is not None:
        cu, cov_ned = read_cov_csv(cov_path)
        n = min(len(cu), len(utime))
        differ = np.flatnonzero(cu[:n] != utime[:n])
        if len(cu) != len(utime) or differ.size:
            bad = int(differ[0]) if differ.size else n
            raise DatasetError(f"{cov_path}: rows must match {path} ({len(utime)} rows); found "
                               f"{len(cu)} rows, first mismatch at row {bad + 1}")
        keep &= _finite_rows(cov_ned)
        cov = cov_ned_to_rep103(cov_ned[keep])
    if not np.any(keep):
        raise DatasetError(f"{path}: no valid (finite) row among {len(utime)}")
    track = PoseTrack(stamps_ns=utime_to_ns(utime[keep]), T=xyzrph_ned_to_T_rep103(xyzrph[keep]),
                      frame_id=frame_id, child_frame_id="base_link", source=path, cov=cov)
    return track, int(np.count_nonzero(~keep))


def compose_relative(T_rel: F64Array) -> F64Array:
    """(M, 4, 4) motions T_prev_cur -> (M, 4, 4) absolute T_origin_cur: T[k] = T[k-1] @ T_rel[k],
    T[0] = T_rel[0] (the first motion is from the origin). SE(3) composition, never a sum."""
    out = np.empty_like(T_rel)
    acc = np.eye(4)
    for k in range(T_rel.shape[0]):
        acc = acc @ T_rel[k]
        out[k] = acc
    return out


def read_odometry_relative(path: Path) -> PoseTrack:
    """Read `odometry_mu.csv` (motion since the previous scan event, one row per scan) and compose it into
    absolute `T_odom_base` (REP-103; F (A B) F = (F A F)(F B F), so composing after the flip is the same).
    DatasetError on unsorted/duplicated times or any non-finite row (a NaN breaks every later pose)."""
    utime, rel = read_xyzrph_csv(path)
    check_strictly_increasing(path, utime)
    bad = ~_finite_rows(rel)
    if np.any(bad):
        raise DatasetError(f"{path}: row {int(np.flatnonzero(bad)[0]) + 1}: non-finite relative motion "
                           "(cannot be composed past)")
    T = compose_relative(xyzrph_ned_to_T_rep103(rel))
    return PoseTrack(stamps_ns=utime_to_ns(utime), T=T, frame_id="odom", child_frame_id="base_link",
                     source=path)


def in_long_gap(sample_ns: Int64Array, stamps: Int64Array, max_gap_s: float | None) -> NDArray[np.bool_]:
    """Mask of stamps strictly inside an interval between consecutive samples longer than max_gap_s
    (stamps on a sample are never in a gap). None disables the rule."""
    if max_gap_s is None or len(sample_ns) < 2:
        return np.zeros(len(stamps), dtype=bool)
    gap = np.diff(sample_ns) > round(max_gap_s * 1e9)
    j = np.clip(np.searchsorted(sample_ns, stamps, side="right") - 1, 0, len(sample_ns) - 2)
    nearest = np.clip(np.searchsorted(sample_ns, stamps), 0, len(sample_ns) - 1)
    return gap[j] & (sample_ns[nearest] != stamps)


def list_scan_files(sync_dir: Path) -> tuple[Int64Array, list[str]]:
    """utimes (K,) sorted numerically and the matching file names of `velodyne_sync/*.bin`.
    Non-`.bin` entries are ignored; a `.bin` whose name is not an integer is an error."""
    names: list[str] = []
    utimes: list[int] = []
    try:
        entries = list(os.scandir(sync_dir))
    except OSError as e:
        raise DatasetError(f"{sync_dir}: cannot list velodyne_sync: {e.strerror or e}") from e
    for entry in entries:
        name = entry.name
        if not name.endswith(".bin"):
            continue
        stem = name[:-4]
        if not stem.isdigit():
            raise DatasetError(f"{sync_dir / name}: scan file name must be <utime>.bin with an integer utime")
        names.append(name)
        utimes.append(int(stem))
    if not names:
        raise DatasetError(f"{sync_dir}: velodyne_sync holds no <utime>.bin scan")
    u = np.asarray(utimes, dtype=np.int64)
    order = np.argsort(u, kind="stable")
    u = u[order]
    dup = np.flatnonzero(np.diff(u) == 0)
    if dup.size:
        a, b = names[order[dup[0]]], names[order[dup[0] + 1]]
        raise DatasetError(f"{sync_dir}: {a} and {b} have the same utime {int(u[dup[0]])}")
    return u, [names[i] for i in order]


@dataclass(eq=False)
class NcltSession:
    """One NCLT session, lazily: scan names and poses in memory, points decoded per `scan(i)`.

    Attributes (K = kept scans): date, paths (the files found), utimes (K,) int64 µs, stamps_ns (K,)
    int64, T_map_base (K, 4, 4) and T_odom_base (K, 4, 4) at the scan stamps (REP-103), ground_truth
    (PoseTrack map<-base_link, valid rows), odometry (PoseTrack odom<-base_link, 100 Hz, with cov when
    odometry_cov_100hz.csv exists), skipped (counts of what was dropped, see the module docstring).
    """

    date: str
    paths: SessionPaths
    utimes: Int64Array
    stamps_ns: Int64Array
    scan_names: list[str]
    T_map_base: F64Array
    T_odom_base: F64Array
    ground_truth: PoseTrack
    odometry: PoseTrack
    skipped: dict[str, int] = field(default_factory=dict)

    # ------------------------------------------------------------------ opening

    @classmethod
    def open(cls, root: str | os.PathLike[str], date: str, *, max_gap_s: float | None = 1.0
             ) -> NcltSession:
        """Open session `date` under NCLT root `root` (any layout). `max_gap_s`: scans inside a gap of
        valid ground truth or odometry longer than this are dropped (None: interpolate across any gap)."""
        r = Path(root)
        if not r.is_dir():
            raise DatasetError(f"{r}: NCLT root folder not found")
        try:
            paths = find_session_paths(r, date)
        except ValueError as e:
            raise DatasetError(f"{r}: {e}") from e
        if paths.velodyne_sync is None:
            tried = ", ".join(str(d / "velodyne_sync") for d in session_dir_candidates(r, date))
            raise DatasetError(f"{r}: no velodyne_sync folder for session {date} (looked in {tried})")
        if paths.ground_truth is None:
            raise DatasetError(f"{r}: ground truth groundtruth_{date}.csv not found (looked in "
                               f"{r / 'ground_truth'}, {r}, {r / date})")
        if paths.odometry_mu_100hz is None:
            raise DatasetError(f"{r}: odometry_mu_100hz.csv not found for session {date} (looked in "
                               f"{', '.join(str(d) for d in session_dir_candidates(r, date))})")

        utimes, names = list_scan_files(paths.velodyne_sync)
        gt, gt_nan = read_pose_track(paths.ground_truth, "map")
        odom, odom_nan = read_pose_track(paths.odometry_mu_100hz, "odom", paths.odometry_cov_100hz)
        stamps = utime_to_ns(utimes)
        skipped = {"ground_truth_nan_rows": gt_nan, "odometry_nan_rows": odom_nan}

        keep = np.ones(len(stamps), dtype=bool)
        for name, track in (("ground_truth", gt), ("odometry", odom)):
            inside = track.covers(stamps)
            skipped[f"scans_outside_{name}"] = int(np.count_nonzero(keep & ~inside))
            keep &= inside
            in_gap = keep & in_long_gap(track.stamps_ns, stamps, max_gap_s)
            skipped[f"scans_in_{name}_gap"] = int(np.count_nonzero(in_gap))
            keep &= ~in_gap
        if any(skipped.values()):
            _log.info("session %s: dropped %s", date, {k: v for k, v in skipped.items() if v})
        if not np.any(keep):
            raise DatasetError(
                f"{paths.velodyne_sync}: none of {len(utimes)} scans lies inside the ground truth "
                f"({paths.ground_truth.name}) and odometry spans (skipped: {skipped})")
        stamps = stamps[keep]
        return cls(
            date=date,
            paths=paths,
            utimes=utimes[keep],
            stamps_ns=stamps,
            scan_names=[n for n, k in zip(names, keep.tolist(), strict=True) if k],
            T_map_base=gt.interpolate(stamps),
            T_odom_base=odom.interpolate(stamps),
            ground_truth=gt,
            odometry=odom,
            skipped=skipped,
        )

    # ------------------------------------------------------------------ scans

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def scan_path(self, i: int) -> Path:
        assert self.paths.velodyne_sync is not None
        return self.paths.velodyne_sync / self.scan_names[i]

    def scan(self, i: int) -> Scan:
        """Decode kept scan i (0 <= i < len). IndexError outside; DatasetError on a corrupt file."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"scan index {i} outside 0..{n - 1} of session {self.date}")
        i %= n
        path = self.scan_path(i)
        points, intensity, laser = read_velodyne_sync(path)
        return Scan(index=i, stamp_ns=int(self.stamps_ns[i]), utime=int(self.utimes[i]), path=path,
                    points_base=points, intensity=intensity, laser_id=laser,
                    T_map_base=self.T_map_base[i], T_odom_base=self.T_odom_base[i])

    def iter_scans(self, start: int = 0, stop: int | None = None) -> Iterator[Scan]:
        """Decode scans start..stop-1 one at a time (never all in memory)."""
        for i in range(start, len(self) if stop is None else min(stop, len(self))):
            yield self.scan(i)

    def __iter__(self) -> Iterator[Scan]:
        return self.iter_scans()

    def index_at(self, stamp_ns: int) -> int:
        """Index of the last kept scan with stamp <= stamp_ns (0 if before the first)."""
        return max(int(np.searchsorted(self.stamps_ns, stamp_ns, side="right")) - 1, 0)

    @property
    def duration_s(self) -> float:
        return float(self.stamps_ns[-1] - self.stamps_ns[0]) / 1e9

    # ------------------------------------------------------------------ optional files

    def odometry_cov_at_scans(self) -> F64Array:
        """(K, 6, 6) odometry covariance at the scan stamps (REP-103 axes). DatasetError if no cov file."""
        return self.odometry.interpolate_cov(self.stamps_ns)

    def ground_truth_cov(self) -> tuple[Int64Array, F64Array]:
        """Ground-truth covariance at the SLAM nodes: stamps_ns (M,), cov (M, 6, 6) in REP-103 axes.
        DatasetError when cov_<date>.csv is absent or malformed."""
        if self.paths.ground_truth_cov is None:
            raise DatasetError(f"{self.paths.root}: cov_{self.date}.csv not found (looked in "
                               f"ground_truth_cov/, the root and {self.date}/)")
        u, cov = read_cov_csv(self.paths.ground_truth_cov)
        check_strictly_increasing(self.paths.ground_truth_cov, u)
        return utime_to_ns(u), cov_ned_to_rep103(cov)

    def odometry_relative(self) -> PoseTrack:
        """`odometry_mu.csv` composed into absolute T_odom_base (REP-103), one pose per row."""
        if self.paths.odometry_mu is None:
            raise DatasetError(f"{self.paths.root}: odometry_mu.csv not found for session {self.date}")
        return read_odometry_relative(self.paths.odometry_mu)
