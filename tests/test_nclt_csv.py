"""NCLT CSVs: bit-exact round trips, the covariance upper-triangle layout, and bad input as DatasetError."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.errors import DatasetError
from common.nclt import (
    read_cov_csv,
    read_xyzrph_csv,
    write_cov_csv,
    write_groundtruth_csv,
    write_odometry_cov_100hz,
    write_odometry_mu_100hz,
    write_odometry_mu_relative,
)
from common.nclt_io import check_strictly_increasing

FIXTURES = Path(__file__).parent / "fixtures" / "nclt"
UT0 = 1326030975726043


def _awkward_floats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Values whose text form is easy to get wrong: tiny, huge, negative zero, 0.1-style decimals."""
    v = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
    flat = v.reshape(-1)
    flat[:4] = [-0.0, 0.1, 1.0 / 3.0, np.nextafter(1.0, 2.0)]
    return v


@pytest.mark.parametrize("writer",
                         [write_groundtruth_csv, write_odometry_mu_100hz, write_odometry_mu_relative])
def test_pose_csv_roundtrip_is_bit_exact(tmp_path: Path, writer) -> None:
    rng = np.random.default_rng(10)
    ut = UT0 + np.cumsum(rng.integers(1, 20000, 50)).astype(np.int64)
    x = _awkward_floats(rng, (50, 6))
    x[3] = np.nan  # NaN rows are allowed (real ground truth has them)
    path = tmp_path / "poses.csv"
    writer(path, ut, x)
    gu, gx = read_xyzrph_csv(path)
    assert gu.dtype == np.int64
    np.testing.assert_array_equal(gu, ut)
    assert gx.tobytes() == x.tobytes()
    first = path.read_text().splitlines()[0]
    assert first.startswith(f"{ut[0]},") and "e" not in first.split(",")[0]


@pytest.mark.parametrize("writer", [write_cov_csv, write_odometry_cov_100hz])
def test_cov_csv_roundtrip_and_upper_triangle_order(tmp_path: Path, writer) -> None:
    rng = np.random.default_rng(11)
    a = rng.normal(size=(7, 6, 6))
    cov = a @ a.transpose(0, 2, 1)
    ut = UT0 + np.arange(7, dtype=np.int64) * 10_000
    path = tmp_path / "cov.csv"
    writer(path, ut, cov)
    gu, gc = read_cov_csv(path)
    np.testing.assert_array_equal(gu, ut)
    assert gc.tobytes() == cov.tobytes()
    # Row-major upper triangle: xx, xy, xz, xr, xp, xh, yy, yz, ..., hh.
    fields = [float(s) for s in path.read_text().splitlines()[0].split(",")[1:]]
    assert len(fields) == 21
    assert fields[0] == cov[0, 0, 0] and fields[1] == cov[0, 0, 1] and fields[5] == cov[0, 0, 5]
    assert fields[6] == cov[0, 1, 1] and fields[7] == cov[0, 1, 2] and fields[11] == cov[0, 2, 2]
    assert fields[20] == cov[0, 5, 5]


def test_handwritten_cov_row_becomes_symmetric_matrix(tmp_path: Path) -> None:
    path = tmp_path / "cov_2012-01-08.csv"
    path.write_text(f"{UT0}," + ",".join(str(k) for k in range(1, 22)) + "\n")
    _, cov = read_cov_csv(path)
    expected = np.array([
        [1, 2, 3, 4, 5, 6],
        [2, 7, 8, 9, 10, 11],
        [3, 8, 12, 13, 14, 15],
        [4, 9, 13, 16, 17, 18],
        [5, 10, 14, 17, 19, 20],
        [6, 11, 15, 18, 20, 21],
    ], dtype=float)
    np.testing.assert_array_equal(cov[0], expected)


def test_golden_groundtruth_fixture_reads_nan_row_and_values() -> None:
    ut, x = read_xyzrph_csv(FIXTURES / "groundtruth_2012-01-08.csv")
    assert ut.tolist() == [1326030975700000, 1326030975710000, 1326030975720000, 1326030975730000]
    assert np.all(np.isnan(x[0]))
    np.testing.assert_array_equal(x[1], [10.0, 20.0, -1.0, 0.0, 0.0, np.pi / 2])


def test_writers_reject_wrong_shapes(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="write_groundtruth_csv"):
        write_groundtruth_csv(tmp_path / "a.csv", np.arange(3), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="write_cov_csv"):
        write_cov_csv(tmp_path / "b.csv", np.arange(3), np.zeros((3, 6)))
    with pytest.raises(ValueError, match="utime"):
        write_odometry_mu_100hz(tmp_path / "c.csv", np.arange(3.0), np.zeros((3, 6)))


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (f"{UT0},1,2,3,4,5,6\n{UT0 + 1},1,2,3,4,5\n", "columns"),       # short row
        (f"{UT0},1,2,3,4,5,6,7\n{UT0 + 1},1,2,3,4,5,6,7\n", "columns"),  # 7 values everywhere
        (f"{UT0},1,2,3,4,5,6\n{UT0 + 1},1,2,abc,4,5,6\n", "abc"),        # non-numeric
        ("utime,x,y,z,roll,pitch,heading\n", "utime"),                   # a header line
        (f"{UT0}.5,1,2,3,4,5,6\n", "integer"),                           # fractional utime
        ("", "no rows"),                                                  # empty file
    ],
)
def test_malformed_csv_names_the_file(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "groundtruth_2012-01-08.csv"
    path.write_text(text)
    with pytest.raises(DatasetError, match=r"groundtruth_2012-01-08\.csv") as e:
        read_xyzrph_csv(path)
    assert needle in str(e.value)


def test_missing_csv_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"odometry_mu_100hz\.csv"):
        read_xyzrph_csv(tmp_path / "odometry_mu_100hz.csv")


def test_unsorted_and_duplicated_times_name_file_and_row() -> None:
    path = Path("odometry_mu_100hz.csv")
    check_strictly_increasing(path, np.array([1, 2, 3], dtype=np.int64))
    with pytest.raises(DatasetError, match=r"odometry_mu_100hz\.csv: row 3: duplicated utime 2"):
        check_strictly_increasing(path, np.array([1, 2, 2, 5], dtype=np.int64))
    with pytest.raises(DatasetError, match=r"odometry_mu_100hz\.csv: row 4: utime 2 is earlier"):
        check_strictly_increasing(path, np.array([1, 3, 4, 2, 2], dtype=np.int64))
