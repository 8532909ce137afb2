"""velodyne_sync records and velodyne_hits packets: golden bytes, unsigned decoding, bit-exact round trips."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from common.errors import DatasetError
from common.nclt import (
    HDL32E_ELEVATION_DEG,
    HDL32E_RING_OF_LASER,
    VELODYNE_RECORD_DTYPE,
    decode_velodyne_records,
    decode_velodyne_records_ned,
    encode_velodyne_records,
    iter_velodyne_hits,
    read_velodyne_sync,
    write_velodyne_hits,
    write_velodyne_sync,
)

FIXTURES = Path(__file__).parent / "fixtures" / "nclt"
GOLDEN_BIN = FIXTURES / "1326030975726043.bin"
GOLDEN_HITS = FIXTURES / "velodyne_hits.bin"

# Hand-computed from the fixture's uint16 values (see tests/fixtures/nclt/README.md), REP-103 base_link:
# x = u*0.005 - 100, y = -(u*0.005 - 100), z = -(u*0.005 - 100).
GOLDEN_POINTS_BASE = np.array([
    [70.0, 0.0, 1.0],           # x=34000 -> +70 m, y=20000 -> 0, z=19800 -> NED -1 m -> up +1 m
    [-100.0, -227.675, -63.835],  # x=0, y=65535, z=32767
    [63.84, 50.0, -2.5],        # x=32768 (an int16 reader gives -32768), y=10000, z=20500
])
GOLDEN_INTENSITY = np.array([200, 0, 255], dtype=np.uint8)
GOLDEN_LASER = np.array([31, 0, 5], dtype=np.uint8)


def _random_scan(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pts = rng.uniform(-100.0, 227.675, size=(n, 3))
    return pts, rng.integers(0, 256, n).astype(np.uint8), rng.integers(0, 32, n).astype(np.uint8)


def test_golden_bin_decodes_unsigned_and_far_points() -> None:
    pts, inten, laser = read_velodyne_sync(GOLDEN_BIN)
    assert pts.dtype == np.float32 and pts.shape == (3, 3)
    np.testing.assert_allclose(pts, GOLDEN_POINTS_BASE, atol=8e-6, rtol=0)
    assert pts[0, 0] == 70.0  # exactly representable, and the decoder rounds correctly
    np.testing.assert_array_equal(inten, GOLDEN_INTENSITY)
    np.testing.assert_array_equal(laser, GOLDEN_LASER)
    # The bug this guards against: an int16 reader wraps x = 70 m to a negative coordinate.
    raw = np.fromfile(GOLDEN_BIN, dtype=np.dtype([("x", "<i2"), ("y", "<i2"), ("z", "<i2"),
                                                   ("i", "u1"), ("l", "u1")]))
    assert raw["x"][0] * 0.005 - 100.0 < 0.0


def test_golden_bin_matches_float64_reference_and_reencodes_to_same_bytes() -> None:
    data = GOLDEN_BIN.read_bytes()
    ref, inten, laser = decode_velodyne_records_ned(data)
    np.testing.assert_allclose(ref, GOLDEN_POINTS_BASE * [1, -1, -1], atol=1e-9)
    assert encode_velodyne_records(ref, inten, laser) == data


def test_fast_decoder_equals_obvious_reference() -> None:
    rng = np.random.default_rng(1)
    rec = np.zeros(5000, dtype=VELODYNE_RECORD_DTYPE)
    for k in ("x", "y", "z"):
        rec[k] = rng.integers(0, 65536, rec.size)
    rec["i"] = rng.integers(0, 256, rec.size)
    rec["l"] = rng.integers(0, 32, rec.size)
    data = rec.tobytes()
    fast, fi, fl = decode_velodyne_records(data)
    ref, _, _ = decode_velodyne_records_ned(data)
    # float32 result vs float64 reference (flipped): the float32 nearest the exact value (<= 7.7e-6 m
    # at 227 m), far below the 5 mm quantum.
    np.testing.assert_allclose(fast, ref * [1, -1, -1], atol=8e-6, rtol=0)
    np.testing.assert_array_equal(fi, rec["i"])
    np.testing.assert_array_equal(fl, rec["l"])
    # Same bytes again from the float32 REP-103 points.
    assert encode_velodyne_records(fast.astype(np.float64) * [1, -1, -1], fi, fl) == data


def test_write_read_roundtrip_is_bit_exact_after_quantisation(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    pts, inten, laser = _random_scan(rng, 2000)
    path = tmp_path / "s" / "velodyne_sync" / "1000.bin"
    write_velodyne_sync(path, pts, inten, laser)
    assert path.stat().st_size == 8 * 2000
    got, gi, gl = read_velodyne_sync(path)
    ned = got.astype(np.float64) * [1, -1, -1]
    assert np.abs(ned - pts).max() <= 0.0025 + 1e-5  # half the 5 mm quantum
    np.testing.assert_array_equal(gi, inten)
    np.testing.assert_array_equal(gl, laser)
    assert encode_velodyne_records(ned, gi, gl) == path.read_bytes()


def test_encoder_rounds_and_clips_to_the_fixed_point_range() -> None:
    pts = np.array([[-150.0, 300.0, 0.0024], [70.0, -100.0, 0.0026]])
    rec = np.frombuffer(encode_velodyne_records(pts, np.zeros(2, np.uint8), np.zeros(2, np.uint8)),
                        dtype=VELODYNE_RECORD_DTYPE)
    assert rec["x"].tolist() == [0, 34000]
    assert rec["y"].tolist() == [65535, 0]
    assert rec["z"].tolist() == [20000, 20001]


@pytest.mark.parametrize(
    ("pts", "inten", "laser"),
    [
        (np.zeros((4, 2)), np.zeros(4, np.uint8), np.zeros(4, np.uint8)),
        (np.zeros((4, 3)), np.zeros(3, np.uint8), np.zeros(4, np.uint8)),
        (np.zeros((4, 3)), np.zeros(4, np.uint8), np.zeros((4, 1), np.uint8)),
        (np.full((1, 3), np.nan), np.zeros(1, np.uint8), np.zeros(1, np.uint8)),
        (np.zeros((1, 3)), np.array([256]), np.zeros(1, np.uint8)),
    ],
)
def test_encoder_rejects_bad_shapes_and_values(pts: np.ndarray, inten: np.ndarray, laser: np.ndarray) -> None:
    with pytest.raises(ValueError, match="encode_velodyne_records"):
        encode_velodyne_records(pts, inten, laser)


def test_bin_size_not_multiple_of_8_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "1326030975726043.bin"
    path.write_bytes(GOLDEN_BIN.read_bytes() + b"\x00\x01\x02")
    with pytest.raises(DatasetError, match=r"1326030975726043\.bin") as e:
        read_velodyne_sync(path)
    assert "multiple of" in str(e.value)


def test_empty_and_missing_bin_name_the_file(tmp_path: Path) -> None:
    empty = tmp_path / "1000.bin"
    empty.write_bytes(b"")
    with pytest.raises(DatasetError, match=r"1000\.bin.*empty"):
        read_velodyne_sync(empty)
    with pytest.raises(DatasetError, match=r"2000\.bin"):
        read_velodyne_sync(tmp_path / "2000.bin")


def test_golden_hits_packets() -> None:
    packets = list(iter_velodyne_hits(GOLDEN_HITS))
    assert [p[0] for p in packets] == [1326030975726043, 1326030975826043]
    np.testing.assert_allclose(packets[0][1], GOLDEN_POINTS_BASE[[0, 2]], atol=8e-6, rtol=0)
    np.testing.assert_array_equal(packets[0][2], GOLDEN_INTENSITY[[0, 2]])
    np.testing.assert_allclose(packets[1][1], GOLDEN_POINTS_BASE[[1]], atol=8e-6, rtol=0)
    np.testing.assert_array_equal(packets[1][3], GOLDEN_LASER[[1]])


def test_hits_roundtrip_and_header_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    packets = [(1_000_000 + 100 * k, *_random_scan(rng, int(rng.integers(1, 50)))) for k in range(5)]
    path = tmp_path / "velodyne_hits.bin"
    write_velodyne_hits(path, packets)
    data = path.read_bytes()
    magic = struct.unpack_from("<4H", data, 0)
    n0 = struct.unpack_from("<I", data, 8)[0]
    utime0 = struct.unpack_from("<Q", data, 12)[0]
    assert magic == (44444,) * 4 and n0 == len(packets[0][1]) and utime0 == 1_000_000
    assert len(data) == sum(24 + 8 * len(p[1]) for p in packets)
    for (ut, pts, inten, laser), (gu, gp, gi, gl) in zip(packets, iter_velodyne_hits(path), strict=True):
        assert gu == ut
        ned = gp.astype(np.float64) * [1, -1, -1]
        assert encode_velodyne_records(ned, gi, gl) == encode_velodyne_records(pts, inten, laser)
        np.testing.assert_array_equal(gl, laser)


def test_hits_bad_magic_and_truncation_name_the_file(tmp_path: Path) -> None:
    data = bytearray(GOLDEN_HITS.read_bytes())
    bad = tmp_path / "bad_velodyne_hits.bin"
    data[0] = 0
    bad.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"bad_velodyne_hits\.bin.*magic"):
        list(iter_velodyne_hits(bad))
    cut = tmp_path / "cut_velodyne_hits.bin"
    cut.write_bytes(GOLDEN_HITS.read_bytes()[:-3])
    with pytest.raises(DatasetError, match=r"cut_velodyne_hits\.bin.*truncated"):
        list(iter_velodyne_hits(cut))


def test_decoder_accepts_arrays_as_raw_bytes() -> None:
    data = GOLDEN_BIN.read_bytes()
    as_u16 = np.frombuffer(data, dtype="<u2").copy()
    pts, inten, _ = decode_velodyne_records(as_u16)
    np.testing.assert_array_equal(pts, read_velodyne_sync(GOLDEN_BIN)[0])
    np.testing.assert_array_equal(inten, GOLDEN_INTENSITY)


def test_hdl32e_laser_tables() -> None:
    e = HDL32E_ELEVATION_DEG
    np.testing.assert_allclose(e[[0, 1, 2, 3, 4, 5]], [-30.67, -9.33, -29.33, -8.00, -28.00, -6.67], atol=0.01)
    np.testing.assert_allclose(e[[30, 31]], [-10.67, 10.67], atol=0.01)
    assert e[15] == 0.0 and HDL32E_RING_OF_LASER[15] == 23  # the horizontal beam
    ring = HDL32E_RING_OF_LASER
    assert sorted(ring.tolist()) == list(range(32))
    assert np.all(np.diff(e[np.argsort(ring)]) > 0)  # rings run bottom to top
    assert ring[[0, 2, 30, 1, 31]].tolist() == [0, 1, 15, 16, 31]
