"""NcltSession: layout detection, lazy scans in time order, poses at scan stamps, drops counted, bad input."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from common.errors import DatasetError
from common.geometry import matrix_to_xyzrph
from common.nclt import (
    NcltSession,
    available_dates,
    encode_velodyne_records,
    find_session_paths,
    session_paths,
    write_cov_csv,
    write_groundtruth_csv,
    write_odometry_cov_100hz,
    write_odometry_mu_100hz,
    write_odometry_mu_relative,
    write_velodyne_sync,
)
from common.nclt_session import list_scan_files

DATE = "2012-01-08"
GT0 = 1_326_030_975_000_000  # µs
GT_RATE_US = 10_000  # 100 Hz
N_GT = 301  # 3 s of ground truth
# Scan times (µs): two before the ground truth, two after, one on each end sample, written out of order.
SCAN_US = [GT0 + 3_500_000, GT0 - 5_000, GT0 - 1, GT0, GT0 + 200_000, GT0 + 400_000, GT0 + 1_000_000,
           GT0 + 2_995_000, GT0 + 3_000_000, GT0 + 3_000_001]
INSIDE = sorted(u for u in SCAN_US if GT0 <= u <= GT0 + 3_000_000)


def _gt_xyzrph(t_us: np.ndarray) -> np.ndarray:
    """A smooth NED trajectory: 2 m/s North-East-ish circle arc, gentle roll/pitch, heading turning."""
    s = (t_us - GT0) / 1e6
    return np.column_stack([2 * s, 0.5 * s**2, -0.2 + 0.01 * s, 0.02 * np.sin(s), 0.01 * s, 0.3 * s - 0.1])


def _scan_points(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(100 + k)
    n = 50 + k
    pts = rng.uniform(-90, 220, (n, 3))
    pts[0] = [70.0, 1.0, -2.0]  # far point that an int16 reader wraps
    return pts, rng.integers(0, 256, n).astype(np.uint8), rng.integers(0, 32, n).astype(np.uint8)


def write_session(root: Path, vel_dir: Path, sen_dir: Path, gt_dir: Path, date: str = DATE,
                  gt_rows: np.ndarray | None = None) -> None:
    """Write a tiny session into arbitrary folders (the writers are layout-agnostic)."""
    for k, ut in enumerate(SCAN_US):
        write_velodyne_sync(vel_dir / "velodyne_sync" / f"{ut}.bin", *_scan_points(k))
    t = GT0 + GT_RATE_US * np.arange(N_GT, dtype=np.int64)
    x = _gt_xyzrph(t) if gt_rows is None else gt_rows
    write_groundtruth_csv(gt_dir / f"groundtruth_{date}.csv", t, x)
    # Odometry: starts 0.5 s before ground truth, runs to 3.2 s; its own frame (offset from map).
    to = GT0 - 500_000 + GT_RATE_US * np.arange(371, dtype=np.int64)
    xo = _gt_xyzrph(to) + np.array([1.0, -2.0, 0.0, 0.0, 0.0, 0.2])
    write_odometry_mu_100hz(sen_dir / "odometry_mu_100hz.csv", to, xo)
    cov = np.repeat(np.diag([1.0, 2, 3, 4, 5, 6])[None], len(to), 0)
    cov[:, 0, 1] = cov[:, 1, 0] = 0.5
    cov[:, 1, 5] = cov[:, 5, 1] = 0.25
    cov *= (1 + np.arange(len(to)))[:, None, None]
    write_odometry_cov_100hz(sen_dir / "odometry_cov_100hz.csv", to, cov)
    rel = np.tile([0.1, 0.0, 0.0, 0.0, 0.0, 0.05], (len(SCAN_US), 1))
    write_odometry_mu_relative(sen_dir / "odometry_mu.csv", np.array(sorted(SCAN_US)), rel)
    write_cov_csv(gt_dir.parent / "ground_truth_cov" / f"cov_{date}.csv" if gt_dir.name == "ground_truth"
                  else gt_dir / f"cov_{date}.csv", t[::100], np.repeat(np.eye(6)[None], len(t[::100]), 0))


def canonical(root: Path, date: str = DATE, **kw) -> None:
    sp = session_paths(root, date)
    assert sp.velodyne_sync is not None and sp.ground_truth is not None
    write_session(root, sp.velodyne_sync.parent, sp.velodyne_sync.parent, sp.ground_truth.parent, date, **kw)


def test_canonical_layout_paths() -> None:
    sp = session_paths("/data/nclt", DATE)
    assert str(sp.velodyne_sync) == "/data/nclt/2012-01-08/velodyne_sync"
    assert str(sp.odometry_mu_100hz) == "/data/nclt/2012-01-08/odometry_mu_100hz.csv"
    assert str(sp.odometry_cov_100hz) == "/data/nclt/2012-01-08/odometry_cov_100hz.csv"
    assert str(sp.odometry_mu) == "/data/nclt/2012-01-08/odometry_mu.csv"
    assert str(sp.ground_truth) == "/data/nclt/ground_truth/groundtruth_2012-01-08.csv"
    assert str(sp.ground_truth_cov) == "/data/nclt/ground_truth_cov/cov_2012-01-08.csv"
    assert str(sp.session_dir) == "/data/nclt/2012-01-08"
    with pytest.raises(ValueError, match="YYYY-MM-DD"):
        session_paths("/data", "jan-08")


def test_open_sorts_numerically_drops_outside_and_interpolates(tmp_path: Path) -> None:
    canonical(tmp_path)
    s = NcltSession.open(tmp_path, DATE)
    inside = INSIDE
    assert len(inside) == 6
    assert s.utimes.tolist() == inside
    assert s.stamps_ns.tolist() == [u * 1000 for u in inside]
    assert s.skipped == {"ground_truth_nan_rows": 0, "odometry_nan_rows": 0, "scans_outside_ground_truth": 4,
                         "scans_in_ground_truth_gap": 0, "scans_outside_odometry": 0,
                         "scans_in_odometry_gap": 0}
    assert len(s) == 6
    # Ground truth at the scan stamps: the REP-103 image of the analytic NED trajectory.
    exp = _gt_xyzrph(np.array(inside, dtype=float)) * [1, -1, -1, 1, -1, -1]
    got = matrix_to_xyzrph(s.T_map_base)
    np.testing.assert_allclose(got[:, :3], exp[:, :3], atol=2e-3)  # linear interpolation of a curve
    np.testing.assert_allclose(got[:, 3:], exp[:, 3:], atol=1e-4)
    np.testing.assert_allclose(s.T_map_base[0], s.ground_truth.T[0], atol=1e-12)  # on a sample
    odo = matrix_to_xyzrph(s.T_odom_base)
    np.testing.assert_allclose(odo[:, 5], exp[:, 5] - 0.2, atol=1e-4)
    # Scans decoded lazily, in the same order, points in REP-103.
    scans = list(s)
    assert [sc.index for sc in scans] == list(range(6))
    k_all = SCAN_US.index(inside[1])
    pts, inten, laser = _scan_points(k_all)
    sc = s.scan(1)
    assert sc.stamp_ns == inside[1] * 1000 and sc.path.name == f"{inside[1]}.bin"
    assert sc.points_base.dtype == np.float32
    assert encode_velodyne_records(sc.points_base.astype(float) * [1, -1, -1], sc.intensity, sc.laser_id) == \
        encode_velodyne_records(pts, inten, laser)
    np.testing.assert_allclose(sc.points_base[0], [70.0, -1.0, 2.0], atol=1e-5)
    np.testing.assert_array_equal(sc.T_map_base, s.T_map_base[1])
    assert [x.index for x in s.iter_scans(2, 4)] == [2, 3]
    assert s.scan(-1).utime == inside[-1]
    with pytest.raises(IndexError):
        s.scan(6)
    assert s.index_at(inside[2] * 1000 + 1) == 2
    assert s.duration_s == pytest.approx((inside[-1] - inside[0]) / 1e6)


def test_covariances_and_optional_files(tmp_path: Path) -> None:
    canonical(tmp_path)
    s = NcltSession.open(tmp_path, DATE)
    assert s.odometry.cov is not None
    c = s.odometry.cov[0]
    # NED xy and yh covariances flip sign in REP-103 (J = diag(1,-1,-1,1,-1,-1)): xy -> -xy, yh -> +yh.
    assert c[0, 1] == -0.5 and c[1, 5] == 0.25 and c[5, 5] == 6.0
    cs = s.odometry_cov_at_scans()
    assert cs.shape == (6, 6, 6) and np.all(np.linalg.eigvalsh(cs) > 0)
    t, gcov = s.ground_truth_cov()
    assert len(t) == 4 and np.array_equal(gcov[0], np.eye(6))
    rel = s.odometry_relative()
    assert len(rel) == len(SCAN_US)
    np.testing.assert_allclose(matrix_to_xyzrph(rel.T[1])[5], -0.1)  # two relative headings of 0.05


def test_nan_ground_truth_rows_are_dropped_and_counted(tmp_path: Path) -> None:
    t = GT0 + GT_RATE_US * np.arange(N_GT, dtype=np.int64)
    x = _gt_xyzrph(t)
    x[:20] = np.nan  # like 2012-01-08: the session starts with NaN rows
    x[90:205] = np.nan  # rows 0.89 s and 2.05 s are 1.16 s apart (> max_gap_s = 1 s): the +1.0 s scan
    x[40, 3] = np.inf  # drops row 0.40 s: the +0.4 s scan is interpolated across 20 ms instead
    canonical(tmp_path, gt_rows=x)
    s = NcltSession.open(tmp_path, DATE)
    assert s.skipped["ground_truth_nan_rows"] == 20 + 115 + 1
    # GT0 is now before the first valid row (0.2 s); GT0 + 1.0 s is inside the gap.
    assert s.skipped["scans_outside_ground_truth"] == 4 + 1
    assert s.skipped["scans_in_ground_truth_gap"] == 1
    assert s.utimes.tolist() == [GT0 + 200_000, GT0 + 400_000, GT0 + 2_995_000, GT0 + 3_000_000]
    assert np.all(np.isfinite(s.T_map_base))
    exp = _gt_xyzrph(np.array([GT0 + 400_000.0])) * [1, -1, -1, 1, -1, -1]
    np.testing.assert_allclose(matrix_to_xyzrph(s.T_map_base[1]), exp[0], atol=1e-3)
    relaxed = NcltSession.open(tmp_path, DATE, max_gap_s=None)
    assert relaxed.skipped["scans_in_ground_truth_gap"] == 0 and len(relaxed) == 5


LAYOUTS = {
    "canonical": lambda r: (r / DATE, r / DATE, r / "ground_truth"),
    "vel_sen_gt_in_root": lambda r: (r / f"{DATE}_vel", r / f"{DATE}_sen", r),
    "vel_sen_nested": lambda r: (r / f"{DATE}_vel" / DATE, r / f"{DATE}_sen" / DATE, r / "ground_truth"),
    "data_folders_gt_in_session": lambda r: (r / "velodyne_data" / DATE, r / "sensor_data" / DATE, r / DATE),
    "velodyne_data_and_root_gt": lambda r: (r / "velodyne_data" / DATE, r / DATE, r),
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_layout_variants_are_detected(tmp_path: Path, layout: str) -> None:
    vel, sen, gt = LAYOUTS[layout](tmp_path)
    write_session(tmp_path, vel, sen, gt)
    sp = find_session_paths(tmp_path, DATE)
    assert sp.velodyne_sync == vel / "velodyne_sync"
    assert sp.odometry_mu_100hz == sen / "odometry_mu_100hz.csv"
    assert sp.odometry_cov_100hz == sen / "odometry_cov_100hz.csv"
    assert sp.odometry_mu == sen / "odometry_mu.csv"
    assert sp.ground_truth == gt / f"groundtruth_{DATE}.csv"
    assert sp.ground_truth_cov is not None
    s = NcltSession.open(tmp_path, DATE)
    assert len(s) == 6 and s.scan(0).points_base.shape[1] == 3
    assert available_dates(tmp_path) == [DATE]


def test_available_dates_lists_sessions(tmp_path: Path) -> None:
    canonical(tmp_path, "2012-01-08")
    canonical(tmp_path, "2012-02-12")
    (tmp_path / "2013-01-10").mkdir()  # no velodyne_sync: not a session
    assert available_dates(tmp_path) == ["2012-01-08", "2012-02-12"]


# ------------------------------------------------------------------ bad input


def _open_err(root: Path) -> str:
    with pytest.raises(DatasetError) as e:
        NcltSession.open(root, DATE)
    return str(e.value)


def test_scan_names_sort_numerically_not_lexicographically(tmp_path: Path) -> None:
    d = tmp_path / "velodyne_sync"
    for u in (1000, 999, 20, 1001):
        write_velodyne_sync(d / f"{u}.bin", np.zeros((1, 3)), np.zeros(1, np.uint8), np.zeros(1, np.uint8))
    utimes, names = list_scan_files(d)
    assert utimes.tolist() == [20, 999, 1000, 1001]
    assert names == ["20.bin", "999.bin", "1000.bin", "1001.bin"]
    write_velodyne_sync(d / "0999.bin", np.zeros((1, 3)), np.zeros(1, np.uint8), np.zeros(1, np.uint8))
    with pytest.raises(DatasetError, match=r"0999\.bin|999\.bin"):
        list_scan_files(d)


def test_missing_root_or_velodyne_sync(tmp_path: Path) -> None:
    assert "nope" in _open_err(tmp_path / "nope")
    canonical(tmp_path)
    shutil.rmtree(tmp_path / DATE / "velodyne_sync")
    assert "velodyne_sync" in _open_err(tmp_path)


def test_empty_velodyne_sync(tmp_path: Path) -> None:
    canonical(tmp_path)
    for f in (tmp_path / DATE / "velodyne_sync").iterdir():
        f.unlink()
    (tmp_path / DATE / "velodyne_sync" / "notes.txt").write_text("not a scan")
    msg = _open_err(tmp_path)
    assert "velodyne_sync" in msg and "no <utime>.bin" in msg


def test_bad_scan_name(tmp_path: Path) -> None:
    canonical(tmp_path)
    (tmp_path / DATE / "velodyne_sync" / "12abc.bin").write_bytes(b"\0" * 8)
    assert "12abc.bin" in _open_err(tmp_path)


def test_missing_ground_truth_and_odometry(tmp_path: Path) -> None:
    canonical(tmp_path)
    (tmp_path / "ground_truth" / f"groundtruth_{DATE}.csv").unlink()
    assert f"groundtruth_{DATE}.csv" in _open_err(tmp_path)
    canonical(tmp_path)
    (tmp_path / DATE / "odometry_mu_100hz.csv").unlink()
    assert "odometry_mu_100hz.csv" in _open_err(tmp_path)


def test_corrupt_scan_raises_for_that_scan_only(tmp_path: Path) -> None:
    canonical(tmp_path)
    s = NcltSession.open(tmp_path, DATE)
    bad = s.scan_path(2)
    bad.write_bytes(bad.read_bytes()[:-1])
    with pytest.raises(DatasetError, match=re.escape(bad.name)) as e:
        s.scan(2)
    assert "multiple of" in str(e.value)
    assert s.scan(3).points_base.shape[0] > 0


def _rewrite_gt(root: Path, mutate) -> Path:
    path = root / "ground_truth" / f"groundtruth_{DATE}.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(mutate(lines)) + "\n")
    return path


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda ls: [ls[0], ls[2], ls[1], *ls[3:]], "row 3: utime"),                        # unsorted
        (lambda ls: [ls[0], ls[1], ls[1], *ls[2:]], "row 3: duplicated utime"),             # duplicated
        (lambda ls: [*ls[:5], ls[5].rsplit(",", 1)[0], *ls[6:]], "columns"),               # short row
        (lambda ls: [*ls[:5], ls[5].replace(",", ",x", 1), *ls[6:]], "could not convert"),  # non-numeric
        (lambda ls: [], "no rows"),                                                          # empty
    ],
)
def test_bad_ground_truth_names_the_file(tmp_path: Path, mutate, needle: str) -> None:
    canonical(tmp_path)
    _rewrite_gt(tmp_path, mutate)
    msg = _open_err(tmp_path)
    assert f"groundtruth_{DATE}.csv" in msg and needle in msg


def test_odometry_cov_rows_must_match(tmp_path: Path) -> None:
    canonical(tmp_path)
    p = tmp_path / DATE / "odometry_cov_100hz.csv"
    p.write_text("\n".join(p.read_text().splitlines()[:-1]) + "\n")
    msg = _open_err(tmp_path)
    assert "odometry_cov_100hz.csv" in msg and "rows must match" in msg


def test_no_scan_inside_ground_truth(tmp_path: Path) -> None:
    canonical(tmp_path)
    for u in SCAN_US:
        if GT0 <= u <= GT0 + 3_000_000:
            (tmp_path / DATE / "velodyne_sync" / f"{u}.bin").unlink()
    msg = _open_err(tmp_path)
    assert "velodyne_sync" in msg and "none of 4 scans" in msg


def test_scans_outside_odometry_are_dropped_and_counted(tmp_path: Path) -> None:
    canonical(tmp_path)
    # Keep odometry rows up to GT0 + 2.5 s (row 300 of the 0.5 s-early odometry): two scans lose it.
    for name in ("odometry_mu_100hz.csv", "odometry_cov_100hz.csv"):
        p = tmp_path / DATE / name
        p.write_text("\n".join(p.read_text().splitlines()[:301]) + "\n")
    s = NcltSession.open(tmp_path, DATE)
    assert s.skipped["scans_outside_ground_truth"] == 4
    assert s.skipped["scans_outside_odometry"] == 2
    assert s.utimes.tolist() == INSIDE[:4]
