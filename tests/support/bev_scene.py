"""A small deterministic scene for the BEV tests: a ground plane, a wall, a box and a pole, seen from a few
poses of a short drive. No ray-casting: surfaces are sampled on fixed grids, so the points are the same on
every machine. Also a minimal 8-bit greyscale PNG writer/reader (zlib), for the golden images.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from common.geometry import euler_to_matrix, invert_transform, make_transform


def scene_points_odom() -> np.ndarray:
    """(N, 3) float64 points of the scene in `odom` (about 4 000)."""
    g = np.arange(-30.0, 30.01, 1.5)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    ground = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -0.5)], 1)  # base_link is 0.5 m up
    wy, wz = np.meshgrid(np.arange(-10.0, 10.01, 0.25), np.arange(-0.5, 2.51, 0.25), indexing="ij")
    wall = np.stack([np.full(wy.size, 20.0), wy.ravel(), wz.ravel()], 1)  # 20 m ahead, 3 m tall
    bx, by = np.meshgrid(np.arange(-8.0, -4.01, 0.25), np.arange(6.0, 10.01, 0.25), indexing="ij")
    box = np.stack([bx.ravel(), by.ravel(), np.full(bx.size, 1.5)], 1)  # top of a 2 m box, behind-left
    a, z = np.meshgrid(np.linspace(0, 2 * np.pi, 12, endpoint=False), np.arange(-0.5, 5.51, 0.2), indexing="ij")
    pole = np.stack([6.0 + 0.2 * np.cos(a.ravel()), -12.0 + 0.2 * np.sin(a.ravel()), z.ravel()], 1)  # right
    return np.concatenate([ground, wall, box, pole])


def drive_poses(n: int = 4) -> list[np.ndarray]:
    """T_odom_base (4, 4) of n scans: forward along x at 1 m per scan, turning 3° per scan."""
    return [make_transform(euler_to_matrix(0.0, 0.0, np.deg2rad(3.0 * i)), np.array([1.0 * i, 0.1 * i, 0.0]))
            for i in range(n)]


def scan_from(T_odom_base: np.ndarray, points_odom: np.ndarray) -> np.ndarray:
    """The scene seen from a pose: (N, 3) float32 in that base_link."""
    T = invert_transform(T_odom_base)
    return (points_odom @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def write_png_gray(path: Path, image: np.ndarray) -> None:
    """(H, W) uint8 -> an 8-bit greyscale PNG (no filtering, zlib level 9)."""
    h, w = image.shape
    raw = b"".join(b"\x00" + image[r].tobytes() for r in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    path.write_bytes(png)


def read_png_gray(path: Path) -> np.ndarray:
    """Read back what write_png_gray writes (8-bit greyscale, filter 0 on every row)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG"
    pos, idat, w, h = 8, b"", 0, 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", body[:10])
            assert (depth, colour) == (8, 0), f"{path}: expected 8-bit greyscale, found {depth}-bit type {colour}"
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, w + 1)
    assert np.all(rows[:, 0] == 0), f"{path}: only unfiltered rows are supported"
    return rows[:, 1:].copy()
