"""Where an NCLT session's files live: the canonical layout the simulator writes, and auto-detection of
the variants seen in the wild (NCLT_FORMAT.md, "Layout of one session").

Detection searches, for each file separately, these session folders in this order (the first that holds
the file wins, so a tree extracted twice in two layouts reads the canonical copy; `SessionPaths` says
which files were picked):

    <root>/<date>/   <root>/<date>_vel/   <root>/<date>_sen/   <root>/<date>_vel/<date>/
    <root>/<date>_sen/<date>/   <root>/velodyne_data/<date>/   <root>/sensor_data/<date>/
    <root>/velodyne_data/<date>_vel/   <root>/sensor_data/<date>_sen/

and ground truth (`groundtruth_<date>.csv`) in `<root>/ground_truth/`, `<root>/`, then `<root>/<date>/`;
its covariance (`cov_<date>.csv`) in `<root>/ground_truth_cov/`, `<root>/`, then `<root>/<date>/`.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

DATE_RE = re.compile(r"^\d{4}-\d{2}-\d{2}$")


@dataclass(frozen=True)
class SessionPaths:
    """The files of one session. Optional files that were not found are None (detection only; the
    canonical layout from `session_paths` fills every field)."""

    root: Path
    date: str
    velodyne_sync: Path | None
    velodyne_hits: Path | None
    odometry_mu_100hz: Path | None
    odometry_cov_100hz: Path | None
    odometry_mu: Path | None
    odometry_cov: Path | None
    ground_truth: Path | None
    ground_truth_cov: Path | None

    @property
    def session_dir(self) -> Path:
        """`<root>/<date>/` for the canonical layout (the folder holding velodyne_sync when detected)."""
        if self.velodyne_sync is not None:
            return self.velodyne_sync.parent
        return self.root / self.date


def _check_date(date: str) -> None:
    if not DATE_RE.match(date):
        raise ValueError(f"session date must look like YYYY-MM-DD, got {date!r}")


def session_paths(root: str | os.PathLike[str], date: str) -> SessionPaths:
    """The canonical layout (what the simulator writes): every path filled, nothing created."""
    _check_date(date)
    r = Path(root)
    s = r / date
    return SessionPaths(
        root=r,
        date=date,
        velodyne_sync=s / "velodyne_sync",
        velodyne_hits=s / "velodyne_hits.bin",
        odometry_mu_100hz=s / "odometry_mu_100hz.csv",
        odometry_cov_100hz=s / "odometry_cov_100hz.csv",
        odometry_mu=s / "odometry_mu.csv",
        odometry_cov=s / "odometry_cov.csv",
        ground_truth=r / "ground_truth" / f"groundtruth_{date}.csv",
        ground_truth_cov=r / "ground_truth_cov" / f"cov_{date}.csv",
    )


def session_dir_candidates(root: Path, date: str) -> list[Path]:
    """Folders that may hold a session's sensor files, in search order."""
    return [
        root / date,
        root / f"{date}_vel",
        root / f"{date}_sen",
        root / f"{date}_vel" / date,
        root / f"{date}_sen" / date,
        root / "velodyne_data" / date,
        root / "sensor_data" / date,
        root / "velodyne_data" / f"{date}_vel",
        root / "sensor_data" / f"{date}_sen",
    ]


def _first(paths: list[Path], want_dir: bool = False) -> Path | None:
    for p in paths:
        if (p.is_dir() if want_dir else p.is_file()):
            return p
    return None


def find_session_paths(root: str | os.PathLike[str], date: str) -> SessionPaths:
    """Detect where the session's files are (any layout above). Missing files are None; the caller
    decides which ones it requires (see `common.nclt.NcltSession.open`)."""
    _check_date(date)
    r = Path(root)
    dirs = session_dir_candidates(r, date)
    gt_dirs = [r / "ground_truth", r, r / date]
    cov_dirs = [r / "ground_truth_cov", r, r / date]
    return SessionPaths(
        root=r,
        date=date,
        velodyne_sync=_first([d / "velodyne_sync" for d in dirs], want_dir=True),
        velodyne_hits=_first([d / "velodyne_hits.bin" for d in dirs]),
        odometry_mu_100hz=_first([d / "odometry_mu_100hz.csv" for d in dirs]),
        odometry_cov_100hz=_first([d / "odometry_cov_100hz.csv" for d in dirs]),
        odometry_mu=_first([d / "odometry_mu.csv" for d in dirs]),
        odometry_cov=_first([d / "odometry_cov.csv" for d in dirs]),
        ground_truth=_first([d / f"groundtruth_{date}.csv" for d in gt_dirs]),
        ground_truth_cov=_first([d / f"cov_{date}.csv" for d in cov_dirs]),
    )


_DATE_IN_NAME = re.compile(r"(\d{4}-\d{2}-\d{2})")


def available_dates(root: str | os.PathLike[str]) -> list[str]:
    """Sorted dates of sessions under `root` that have a velodyne_sync folder, in any layout."""
    r = Path(root)
    found: set[str] = set()
    for base in (r, r / "velodyne_data", r / "sensor_data"):
        if not base.is_dir():
            continue
        for entry in base.iterdir():
            m = _DATE_IN_NAME.match(entry.name)
            if m and entry.is_dir():
                found.add(m.group(1))
    return sorted(d for d in found if find_session_paths(r, d).velodyne_sync is not None)
