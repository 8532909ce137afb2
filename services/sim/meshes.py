"""Triangle-mesh primitives for the simulated world, batched over many objects at once.

Every builder returns a `Mesh`: vertices in the world frame (REP-103, z up, metres, float32),
triangles, and per-triangle attributes the lidar model reads at a hit:
- `kind`: what the surface is (`Kind`), for intensity of the ground, tests and pictures;
- `reflect`: surface reflectivity 0-255 (the mean intensity a perpendicular hit returns);
- `opacity`: 255 for solid surfaces; below that, the chance x 255 that a ray hitting this
  triangle returns from it (foliage, mesh fences): the others pass on (see lidar.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray


class Kind(IntEnum):
    """Surface kinds. GROUND takes its reflectivity from the ground raster, not the triangle."""

    GROUND = 0
    BUILDING = 1
    TRUNK = 2
    BRANCH = 3
    CANOPY = 4
    CONIFER = 5
    POLE = 6
    SIGN = 7
    WALL = 8
    FENCE = 9
    HEDGE = 10
    CAR = 11
    CONSTRUCTION = 12
    BENCH = 13
    CONTAINER = 14


@dataclass
class Mesh:
    """A triangle soup with per-triangle attributes (see module doc). T triangles, V vertices."""

    vertices: NDArray[np.float32]  # (V, 3) world, metres
    triangles: NDArray[np.uint32]  # (T, 3) vertex indices
    kind: NDArray[np.uint8]  # (T,)
    reflect: NDArray[np.uint8]  # (T,)
    opacity: NDArray[np.uint8]  # (T,)

    @staticmethod
    def empty() -> Mesh:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32),
                    np.zeros(0, np.uint8), np.zeros(0, np.uint8), np.zeros(0, np.uint8))

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @staticmethod
    def concat(parts: Sequence[Mesh]) -> Mesh:
        """One mesh of all parts (vertex indices re-based)."""
        parts = [p for p in parts if p.n_triangles > 0]
        if not parts:
            return Mesh.empty()
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Mesh(
            np.concatenate([p.vertices for p in parts]).astype(np.float32, copy=False),
            np.concatenate([p.triangles + np.uint32(o) for p, o in zip(parts, offsets, strict=True)]),
            np.concatenate([p.kind for p in parts]),
            np.concatenate([p.reflect for p in parts]),
            np.concatenate([p.opacity for p in parts]),
        )


def _per_triangle(value: ArrayLike, n_obj: int, tris_per_obj: int) -> NDArray[np.uint8]:
    """Scalar or (n_obj,) attribute -> (n_obj * tris_per_obj,) uint8."""
    v = np.broadcast_to(np.asarray(value), (n_obj,))
    return np.repeat(np.clip(np.rint(v), 0, 255).astype(np.uint8), tris_per_obj)


def _assemble(local: NDArray[np.float64], tris: NDArray[np.int64], kind: Kind, reflect: ArrayLike,
              opacity: ArrayLike) -> Mesh:
    """(n, v, 3) per-object vertices in world + one (t, 3) template -> Mesh of n objects."""
    n, nv = local.shape[:2]
    if n == 0:
        return Mesh.empty()
    base = (np.arange(n, dtype=np.int64) * nv)[:, None, None]
    T = (tris[None] + base).reshape(-1, 3).astype(np.uint32)
    return Mesh(local.reshape(-1, 3).astype(np.float32), T,
                np.full(n * len(tris), int(kind), np.uint8),
                _per_triangle(reflect, n, len(tris)), _per_triangle(opacity, n, len(tris)))


_BOX_V = np.array([[x, y, z] for z in (0.0, 1.0) for y in (-0.5, 0.5) for x in (-0.5, 0.5)])
_BOX_T = np.array([
    [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # bottom, top
    [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # -y, +y
    [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # -x, +x
])


def _rotate_xy(local: NDArray[np.float64], yaw: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    out = local.copy()
    out[..., 0] = c * local[..., 0] - s * local[..., 1]
    out[..., 1] = s * local[..., 0] + c * local[..., 1]
    return out


def boxes(center_xy: ArrayLike, yaw: ArrayLike, size: ArrayLike, z0: ArrayLike, kind: Kind,
          reflect: ArrayLike, opacity: ArrayLike = 255) -> Mesh:
    """Boxes standing on z0: centre (n, 2), yaw (n,) rad, size (n, 3) = length along yaw, width, height."""
    c = np.atleast_2d(np.asarray(center_xy, float))
    n = len(c)
    yaw = np.broadcast_to(np.asarray(yaw, float), (n,))
    size = np.broadcast_to(np.asarray(size, float), (n, 3))
    z0 = np.broadcast_to(np.asarray(z0, float), (n,))
    local = _BOX_V[None] * size[:, None, :]
    v = _rotate_xy(local, yaw)
    v[..., 0] += c[:, None, 0]
    v[..., 1] += c[:, None, 1]
    v[..., 2] += z0[:, None]
    return _assemble(v, _BOX_T, kind, reflect, opacity)


@lru_cache(maxsize=8)
def _prism_template(sides: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Unit-radius prism from z=0 to z=1: ring vertices bottom (0..k-1), top (k..2k-1), cap centres."""
    a = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    v = np.concatenate([np.c_[ring, np.zeros(sides)], np.c_[ring, np.ones(sides)],
                        [[0, 0, 0], [0, 0, 1]]])
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.stack([i, j, sides + j], 1), np.stack([i, sides + j, sides + i], 1)])
    bottom = np.stack([np.full(sides, 2 * sides), j, i], 1)
    top = np.stack([np.full(sides, 2 * sides + 1), sides + i, sides + j], 1)
    return v, np.concatenate([side, bottom, top])


def prisms(center_xy: ArrayLike, radius: ArrayLike, z0: ArrayLike, z1: ArrayLike, kind: Kind,
           reflect: ArrayLike, opacity: ArrayLike = 255, sides: int = 8) -> Mesh:
    """Vertical cylinders (as `sides`-gons) of radius (n,) from z0 (n,) to z1 (n,)."""
    c = np.atleast_2d(np.asarray(center_xy, float))
    n = len(c)
    r = np.broadcast_to(np.asarray(radius, float), (n,))
    z0 = np.broadcast_to(np.asarray(z0, float), (n,))
    z1 = np.broadcast_to(np.asarray(z1, float), (n,))
    tv, tt = _prism_template(sides)
    v = np.empty((n, len(tv), 3))
    v[..., 0] = c[:, None, 0] + r[:, None] * tv[None, :, 0]
    v[..., 1] = c[:, None, 1] + r[:, None] * tv[None, :, 1]
    v[..., 2] = z0[:, None] + (z1 - z0)[:, None] * tv[None, :, 2]
    return _assemble(v, tt, kind, reflect, opacity)


def oriented_prisms(p0: ArrayLike, p1: ArrayLike, radius: ArrayLike, kind: Kind, reflect: ArrayLike,
                    opacity: ArrayLike = 255, sides: int = 6) -> Mesh:
    """Cylinders from p0 (n, 3) to p1 (n, 3) of radius (n,): branches, booms, slanted members."""
    p0 = np.atleast_2d(np.asarray(p0, float))
    p1 = np.atleast_2d(np.asarray(p1, float))
    n = len(p0)
    r = np.broadcast_to(np.asarray(radius, float), (n,))
    axis = p1 - p0
    length = np.linalg.norm(axis, axis=1)
    w = axis / np.maximum(length, 1e-9)[:, None]
    helper = np.where(np.abs(w[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(w, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    vv = np.cross(w, u)
    tv, tt = _prism_template(sides)
    v = (p0[:, None, :]
         + (r[:, None, None] * tv[None, :, 0:1]) * u[:, None, :]
         + (r[:, None, None] * tv[None, :, 1:2]) * vv[:, None, :]
         + (length[:, None, None] * tv[None, :, 2:3]) * w[:, None, :])
    return _assemble(v, tt, kind, reflect, opacity)


def cones(center_xy: ArrayLike, radius: ArrayLike, z0: ArrayLike, z1: ArrayLike, kind: Kind,
          reflect: ArrayLike, opacity: ArrayLike = 255, sides: int = 10) -> Mesh:
    """Upright cones: base radius (n,) at z0 (n,), apex at z1 (n,) (conifers, traffic cones)."""
    c = np.atleast_2d(np.asarray(center_xy, float))
    n = len(c)
    r = np.broadcast_to(np.asarray(radius, float), (n,))
    z0 = np.broadcast_to(np.asarray(z0, float), (n,))
    z1 = np.broadcast_to(np.asarray(z1, float), (n,))
    a = 2 * np.pi * np.arange(sides) / sides
    tv = np.concatenate([np.c_[np.cos(a), np.sin(a), np.zeros(sides)], [[0, 0, 1], [0, 0, 0]]])
    i = np.arange(sides)
    j = (i + 1) % sides
    tt = np.concatenate([np.stack([i, j, np.full(sides, sides)], 1),
                         np.stack([np.full(sides, sides + 1), j, i], 1)])
    v = np.empty((n, len(tv), 3))
    v[..., 0] = c[:, None, 0] + r[:, None] * tv[None, :, 0]
    v[..., 1] = c[:, None, 1] + r[:, None] * tv[None, :, 1]
    v[..., 2] = z0[:, None] + (z1 - z0)[:, None] * tv[None, :, 2]
    return _assemble(v, tt, kind, reflect, opacity)


@lru_cache(maxsize=4)
def _icosphere(subdiv: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Unit icosphere by midpoint subdivision (80 triangles at subdiv 1, 320 at 2)."""
    t = (1.0 + 5 ** 0.5) / 2.0
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdiv):
        mid: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int, mid: dict[tuple[int, int], int] = mid) -> int:
            key = (min(a, b), max(a, b))
            if key not in mid:
                p = verts[a] + verts[b]
                verts.append(p / np.linalg.norm(p))
                mid[key] = len(verts) - 1
            return mid[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return np.array(verts), np.array(faces, dtype=np.int64)


def ellipsoids(center: ArrayLike, radii: ArrayLike, kind: Kind, reflect: ArrayLike,
               opacity: ArrayLike = 255, lumpiness: NDArray[np.float64] | None = None,
               subdiv: int = 1) -> Mesh:
    """Ellipsoids at centre (n, 3) with semi-axes radii (n, 3). `lumpiness` (n, V) scales each
    template vertex radially (1 = smooth), so tree crowns are irregular."""
    c = np.atleast_2d(np.asarray(center, float))
    n = len(c)
    radii = np.broadcast_to(np.asarray(radii, float), (n, 3))
    tv, tt = _icosphere(subdiv)
    scale = np.ones((n, len(tv))) if lumpiness is None else lumpiness
    v = c[:, None, :] + tv[None] * radii[:, None, :] * scale[..., None]
    return _assemble(v, tt, kind, reflect, opacity)


def icosphere_vertex_count(subdiv: int = 1) -> int:
    return len(_icosphere(subdiv)[0])


def heightfield(x0: float, y0: float, res: float, heights: NDArray[np.float64], kind: Kind = Kind.GROUND,
                reflect: int = 0) -> Mesh:
    """Regular grid mesh: heights[i, j] at (x0 + i res, y0 + j res); two triangles per cell."""
    nx, ny = heights.shape
    gx, gy = np.meshgrid(x0 + res * np.arange(nx), y0 + res * np.arange(ny), indexing="ij")
    v = np.stack([gx, gy, heights], axis=-1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    T = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.uint32)
    nt = len(T)
    return Mesh(v, T, np.full(nt, int(kind), np.uint8), np.full(nt, reflect, np.uint8),
                np.full(nt, 255, np.uint8))
