"""NCLT files byte by byte: velodyne records, velodyne_hits packets and the CSVs (NCLT_FORMAT.md).

Everything here works in NCLT's own frames and units (NED world, body x-fwd/y-right/z-down, utime µs);
the REP-103 / nanosecond conversion happens once, in `common.nclt` (the public entry point). The one
exception is `decode_velodyne_records`, which fuses the body→REP-103 flip into the fixed-point scale
because it is the hot path (a session is ~28k scans of up to ~69k points).

Writers write exactly what the readers accept: CSV floats with `repr` (shortest text that round-trips
float64 bit-exactly), utime as a plain integer, no header, '\\n' line ends.
"""

from __future__ import annotations

import os
import struct
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common.errors import DatasetError

#: Fixed point: metres = uint16 * SCALE + OFFSET (range -100 ... +227.675 m, 5 mm steps).
FIXED_SCALE_M = 0.005
FIXED_OFFSET_M = -100.0
#: One velodyne record: x, y, z fixed point (UNSIGNED), intensity, laser id; 8 bytes, little-endian.
VELODYNE_RECORD_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
RECORD_SIZE = 8
#: velodyne_hits.bin packet header: 4 x uint16 magic, uint32 num_hits, uint64 utime, 4 bytes padding.
HITS_MAGIC = 44444
HITS_HEADER = struct.Struct("<4HIQ4x")
assert HITS_HEADER.size == 24

# Decoding straight to REP-103 base_link in two passes: u*0.005 - 100 == (u - 20000) / 200, and the
# body->REP-103 flip (y, z negated) is a divisor of -200. u - 20000 is exact in float32 and IEEE division
# is correctly rounded, so every coordinate is the float32 nearest to the exact metres (max error 7.6e-6 m
# at 227 m), and it is faster than multiply-add (measured in bench/nclt.py's development).
_FIXED_ZERO_U = np.float32(-FIXED_OFFSET_M / FIXED_SCALE_M)  # 20000: the uint16 value of 0 m
_DECODE_DIVISOR_REP103 = np.array([1.0, -1.0, -1.0], dtype=np.float32) * np.float32(1.0 / FIXED_SCALE_M)
assert _FIXED_ZERO_U == 20000.0 and _DECODE_DIVISOR_REP103[0] == 200.0
_FIXED_MAX = np.iinfo(np.uint16).max

#: HDL-32E elevation (degrees) of each laser id, in the hardware's interleaved order (NCLT_FORMAT.md):
#: even ids -30.67, -29.33, ... -10.67, odd ids -9.33, -8.00, ... +10.67. Whether NCLT's laser byte uses
#: this order is unconfirmed (?) in the spec; the simulator writes it so.
_ELEV_SORTED_DEG = (np.arange(32) - 23) * (4.0 / 3.0)  # -30.67 ... 0 ... +10.67 in 1.333° steps
HDL32E_ELEVATION_DEG = np.empty(32)
HDL32E_ELEVATION_DEG[0::2] = _ELEV_SORTED_DEG[:16]
HDL32E_ELEVATION_DEG[1::2] = _ELEV_SORTED_DEG[16:]
#: Bottom-to-top ring index (0 = lowest beam) of each laser id: ring = argsort position of its elevation.
HDL32E_RING_OF_LASER = np.argsort(np.argsort(HDL32E_ELEVATION_DEG, kind="stable"), kind="stable").astype(np.uint8)

Int64Array = NDArray[np.int64]
F64Array = NDArray[np.float64]


# --------------------------------------------------------------------------- velodyne records


def encode_velodyne_records(
    points_body_ned: NDArray[np.floating], intensity: NDArray[np.uint8], laser_id: NDArray[np.uint8]
) -> bytes:
    """Encode points as NCLT velodyne records (8 bytes each).

    points_body_ned (N, 3) metres in the NCLT body frame (x forward, y right, z down); intensity (N,)
    and laser_id (N,) integers 0-255. Coordinates become uint16 = round((m + 100) / 0.005), clipped to
    0 ... 65535 (-100 ... +227.675 m). Raises ValueError on wrong shapes or non-finite points.
    """
    p = np.asarray(points_body_ned, dtype=np.float64)
    inten = np.asarray(intensity)
    laser = np.asarray(laser_id)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"encode_velodyne_records: points must be (N, 3), got {p.shape}")
    n = p.shape[0]
    if inten.shape != (n,) or laser.shape != (n,):
        raise ValueError(
            f"encode_velodyne_records: intensity {inten.shape} and laser_id {laser.shape} must be ({n},)"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError("encode_velodyne_records: points contain NaN or inf")
    for name, a in (("intensity", inten), ("laser_id", laser)):
        if a.size and (not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() > 255):
            raise ValueError(f"encode_velodyne_records: {name} must be integers in 0..255")
    rec = np.empty(n, dtype=VELODYNE_RECORD_DTYPE)
    fixed = np.clip(np.rint((p - FIXED_OFFSET_M) / FIXED_SCALE_M), 0, _FIXED_MAX).astype(np.uint16)
    rec["x"], rec["y"], rec["z"] = fixed[:, 0], fixed[:, 1], fixed[:, 2]
    rec["i"] = inten
    rec["l"] = laser
    return rec.tobytes()


def _as_bytes_array(buf: bytes | bytearray | memoryview | NDArray[np.generic]) -> NDArray[np.uint8]:
    """A flat, contiguous uint8 view of the input (any array is taken as its raw bytes)."""
    if isinstance(buf, np.ndarray):
        return np.ascontiguousarray(buf).reshape(-1).view(np.uint8)
    return np.frombuffer(buf, dtype=np.uint8)


def decode_velodyne_records(
    buf: bytes | bytearray | memoryview | NDArray[np.uint8], source: str = "<bytes>"
) -> tuple[NDArray[np.float32], NDArray[np.uint8], NDArray[np.uint8]]:
    """Decode velodyne records to REP-103 base_link (x fwd, y left, z up).

    Returns points_base (N, 3) float32 metres, intensity (N,) uint8, laser_id (N,) uint8. Coordinates
    are read as UNSIGNED uint16 (an int16 reader wraps everything above +63.835 m). `source` names the
    file in errors. Raises DatasetError when the byte count is not a multiple of 8.
    """
    raw = _as_bytes_array(buf)
    if raw.size % RECORD_SIZE:
        raise DatasetError(
            f"{source}: size {raw.size} bytes is not a multiple of the {RECORD_SIZE}-byte velodyne record"
        )
    n = raw.size // RECORD_SIZE
    words = raw.view("<u2").reshape(n, 4)
    points = np.empty((n, 3), dtype=np.float32)
    np.subtract(words[:, :3], _FIXED_ZERO_U, out=points, dtype=np.float32)
    points /= _DECODE_DIVISOR_REP103
    rec = raw.reshape(n, RECORD_SIZE)
    return points, rec[:, 6].copy(), rec[:, 7].copy()


def decode_velodyne_records_ned(
    buf: bytes | bytearray | memoryview | NDArray[np.uint8], source: str = "<bytes>"
) -> tuple[F64Array, NDArray[np.uint8], NDArray[np.uint8]]:
    """Like `decode_velodyne_records` but in NCLT's body frame (z down), float64: the obvious reference."""
    raw = _as_bytes_array(buf)
    if raw.size % RECORD_SIZE:
        raise DatasetError(
            f"{source}: size {raw.size} bytes is not a multiple of the {RECORD_SIZE}-byte velodyne record"
        )
    rec = raw.view(VELODYNE_RECORD_DTYPE)
    p = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64) * FIXED_SCALE_M + FIXED_OFFSET_M
    return p, rec["i"].copy(), rec["l"].copy()


def read_velodyne_sync(path: str | os.PathLike[str]) -> tuple[NDArray[np.float32], NDArray[np.uint8],
                                                                NDArray[np.uint8]]:
    """Read one `velodyne_sync/<utime>.bin`: (points_base (N,3) f4 REP-103, intensity u1, laser_id u1).

    DatasetError (naming the file) when it is missing, unreadable, empty or not a multiple of 8 bytes.
    """
    try:
        raw = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read velodyne scan: {e.strerror or e}") from e
    if raw.size == 0:
        raise DatasetError(f"{path}: velodyne scan file is empty (expected N x 8-byte records, N >= 1)")
    return decode_velodyne_records(raw, source=str(path))


def write_velodyne_sync(
    path: str | os.PathLike[str],
    points_body_ned: NDArray[np.floating],
    intensity: NDArray[np.uint8],
    laser_id: NDArray[np.uint8],
) -> None:
    """Write one `velodyne_sync/<utime>.bin` (no header, N 8-byte records). Creates the parent folder."""
    data = encode_velodyne_records(points_body_ned, intensity, laser_id)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(data)


def write_velodyne_hits(
    path: str | os.PathLike[str],
    packets: Iterable[tuple[int, NDArray[np.floating], NDArray[np.uint8], NDArray[np.uint8]]],
) -> None:
    """Write `velodyne_hits.bin`: for each (utime, points_ned (N,3), intensity (N,), laser (N,)) a 24-byte
    header (4 x uint16 44444, uint32 N, uint64 utime at offset 12, 4 bytes padding) then N records."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as f:
        for utime, pts, inten, laser in packets:
            body = encode_velodyne_records(pts, inten, laser)
            f.write(HITS_HEADER.pack(HITS_MAGIC, HITS_MAGIC, HITS_MAGIC, HITS_MAGIC,
                                     len(body) // RECORD_SIZE, int(utime)))
            f.write(body)


def iter_velodyne_hits(
    path: str | os.PathLike[str],
) -> Iterator[tuple[int, NDArray[np.float32], NDArray[np.uint8], NDArray[np.uint8]]]:
    """Lazily read `velodyne_hits.bin`: yields (utime µs, points (N,3) f4 REP-103 sensor-ish frame
    (the NED→REP-103 flip applied, as for velodyne_sync), intensity u1, laser_id u1) per packet.

    DatasetError naming the file and byte offset on a bad magic or a truncated packet.
    """
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed in finally; this is a generator
    except OSError as e:
        raise DatasetError(f"{path}: cannot open velodyne_hits: {e.strerror or e}") from e
    try:
        size = os.fstat(f.fileno()).st_size
        offset = 0
        while True:
            head = f.read(HITS_HEADER.size)
            if not head:
                return
            if len(head) < HITS_HEADER.size:
                raise DatasetError(f"{path}: truncated packet header at byte {offset}")
            *magic, n, utime = HITS_HEADER.unpack(head)
            if any(m != HITS_MAGIC for m in magic):
                raise DatasetError(f"{path}: bad packet magic at byte {offset}: expected 4 x {HITS_MAGIC}, "
                                   f"found {magic}")
            # checked against the file size before reading: a damaged count (up to 2**32 hits) must not make
            # read() allocate 32 GiB (MemoryError) before the short read is noticed
            left = size - offset - HITS_HEADER.size
            body = f.read(n * RECORD_SIZE) if n * RECORD_SIZE <= left else f.read(max(left, 0))
            if len(body) < n * RECORD_SIZE:
                raise DatasetError(f"{path}: truncated packet at byte {offset}: header says {n} hits, "
                                   f"found {len(body)} bytes")
            pts, inten, laser = decode_velodyne_records(body, source=f"{path}@{offset}")
            yield utime, pts, inten, laser
            offset += HITS_HEADER.size + n * RECORD_SIZE
    finally:
        f.close()


# --------------------------------------------------------------------------- CSV


def _check_rows(utime: NDArray[np.integer], values: NDArray[np.floating], ncols: int, what: str
                ) -> tuple[Int64Array, F64Array]:
    u = np.asarray(utime)
    v = np.asarray(values, dtype=np.float64)
    if u.ndim != 1 or not (np.issubdtype(u.dtype, np.integer)):
        raise ValueError(f"{what}: utime must be a 1-D integer array, got {u.dtype} {u.shape}")
    if v.shape != (len(u), ncols):
        raise ValueError(f"{what}: values must be ({len(u)}, {ncols}), got {v.shape}")
    return u.astype(np.int64), v


def write_csv_rows(path: str | os.PathLike[str], utime: NDArray[np.integer], values: NDArray[np.floating]
                   ) -> None:
    """Write `utime,v1,...,vk` lines: utime as an integer, floats as `repr` (bit-exact round trip)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rep = float.__repr__
    lines = [
        f"{u},{','.join(map(rep, row))}\n"
        for u, row in zip(np.asarray(utime).tolist(), np.asarray(values, dtype=np.float64).tolist(),
                          strict=True)
    ]
    with open(p, "w", encoding="ascii", newline="\n") as f:
        f.writelines(lines)


def write_groundtruth_csv(path: str | os.PathLike[str], utime: NDArray[np.integer],
                          xyzrph: NDArray[np.floating]) -> None:
    """`groundtruth_<date>.csv`: utime (M,) int µs, xyzrph (M, 6) NED world pose of the body (x, y, z m,
    roll, pitch, heading rad). NaN rows are written as `nan` (the real 2012-01-08 starts with some)."""
    u, v = _check_rows(utime, xyzrph, 6, "write_groundtruth_csv")
    write_csv_rows(path, u, v)


def _cov_upper(cov: NDArray[np.floating], what: str) -> F64Array:
    c = np.asarray(cov, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (6, 6):
        raise ValueError(f"{what}: cov must be (M, 6, 6), got {c.shape}")
    iu = np.triu_indices(6)
    return c[:, iu[0], iu[1]]


def write_cov_csv(path: str | os.PathLike[str], utime: NDArray[np.integer],
                  cov: NDArray[np.floating]) -> None:
    """Covariance CSV (cov_<date>.csv, odometry_cov*.csv): utime then the 21-value upper triangle of each
    (6, 6) covariance over (x, y, z, roll, pitch, heading), row-major (xx, xy, ..., xh, yy, ..., hh)."""
    up = _cov_upper(cov, "write_cov_csv")
    u, v = _check_rows(utime, up, 21, "write_cov_csv")
    write_csv_rows(path, u, v)


def write_odometry_mu_100hz(path: str | os.PathLike[str], utime: NDArray[np.integer],
                            xyzrph: NDArray[np.floating]) -> None:
    """`odometry_mu_100hz.csv`: absolute integrated odometry (odometry frame, NED-style z down)."""
    u, v = _check_rows(utime, xyzrph, 6, "write_odometry_mu_100hz")
    write_csv_rows(path, u, v)


def write_odometry_cov_100hz(path: str | os.PathLike[str], utime: NDArray[np.integer],
                             cov: NDArray[np.floating]) -> None:
    """`odometry_cov_100hz.csv`: one (6, 6) covariance per odometry_mu_100hz row (21-value upper triangle)."""
    write_cov_csv(path, utime, cov)


def write_odometry_mu_relative(path: str | os.PathLike[str], utime: NDArray[np.integer],
                               xyzrph_rel: NDArray[np.floating]) -> None:
    """`odometry_mu.csv`: one row per velodyne_sync scan, the motion since the previous scan event,
    T_prev_cur (pose of the current body in the previous body frame) as x, y, z, roll, pitch, heading.
    The first row is relative to the odometry origin. Readers compose these in SE(3), never sum."""
    u, v = _check_rows(utime, xyzrph_rel, 6, "write_odometry_mu_relative")
    write_csv_rows(path, u, v)


def read_csv_rows(path: str | os.PathLike[str], ncols: int) -> tuple[Int64Array, F64Array]:
    """Read an NCLT CSV with `ncols` values after utime, exactly as on disk (NaN rows kept).

    Returns utime (M,) int64 µs and values (M, ncols) float64. DatasetError naming the file on: missing
    or empty file, a row with another column count, a non-numeric value, a non-integer or non-finite
    utime. (utime is parsed through float64, exact for every integer below 2**53 ≈ year 2255 in µs.)
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: file not found")
    try:
        with open(p, "rb") as f, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled below
            data = np.loadtxt(f, delimiter=",", dtype=np.float64, ndmin=2, comments=None)
    except ValueError as e:
        raise DatasetError(f"{p}: malformed CSV (expected {ncols + 1} numeric columns: utime + {ncols}): {e}"
                           ) from e
    except OSError as e:
        raise DatasetError(f"{p}: cannot read: {e.strerror or e}") from e
    if data.shape[0] == 0:
        raise DatasetError(f"{p}: no rows (expected utime + {ncols} comma-separated values per line)")
    if data.shape[1] != ncols + 1:
        raise DatasetError(f"{p}: expected {ncols + 1} columns (utime + {ncols}), found {data.shape[1]}")
    ut = data[:, 0]
    bad = ~np.isfinite(ut) | (ut != np.round(ut)) | (np.abs(ut) >= 2.0**53)
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0])
        raise DatasetError(f"{p}: row {row + 1}: utime {ut[row]!r} is not an integer microsecond stamp")
    return ut.astype(np.int64), np.ascontiguousarray(data[:, 1:])


def read_xyzrph_csv(path: str | os.PathLike[str]) -> tuple[Int64Array, F64Array]:
    """Read a pose CSV (groundtruth, odometry_mu_100hz, odometry_mu): utime (M,), xyzrph (M, 6), raw."""
    return read_csv_rows(path, 6)


def cov_from_upper(upper: F64Array) -> F64Array:
    """(M, 21) row-major upper triangles -> (M, 6, 6) symmetric covariances."""
    m = upper.shape[0]
    cov = np.empty((m, 6, 6))
    iu = np.triu_indices(6)
    cov[:, iu[0], iu[1]] = upper
    cov[:, iu[1], iu[0]] = upper
    return cov


def read_cov_csv(path: str | os.PathLike[str]) -> tuple[Int64Array, F64Array]:
    """Read a covariance CSV: utime (M,) int64, cov (M, 6, 6) float64 in NCLT's (NED) axes, raw."""
    u, up = read_csv_rows(path, 21)
    return u, cov_from_upper(up)


def check_strictly_increasing(path: str | os.PathLike[str], utime: Int64Array) -> None:
    """DatasetError naming the file and row (1-based line) on a duplicated or decreasing utime."""
    if utime.size < 2:
        return
    d = np.diff(utime)
    bad = np.flatnonzero(d <= 0)
    if not bad.size:
        return
    r = int(bad[0]) + 1  # 0-based index of the offending row; its 1-based line is r + 1
    if d[r - 1] == 0:
        raise DatasetError(f"{path}: row {r + 1}: duplicated utime {int(utime[r])} (same as row {r})")
    raise DatasetError(f"{path}: row {r + 1}: utime {int(utime[r])} is earlier than row {r}'s "
                       f"{int(utime[r - 1])} (expected rows sorted by time)")
