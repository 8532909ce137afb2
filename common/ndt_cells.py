"""Point sets -> NDT cells: per-voxel sufficient statistics, then mean and regularised covariance.

One voxeliser serves both the map build (services/map: scans placed at their ground-truth poses, merged
over many scans) and the per-update scan -> cells step of the filter (services/mcl), so both NDTs are
built the same way; that is why it lives in common/.

- Voxel of a point p at resolution r: ijk = floor(p / r) (int64 per axis, |ijk| < 2^20).
- Per voxel we accumulate count n, Σ l and Σ l lᵀ of *local* coordinates l = p - ijk·r ∈ [0, r)³:
  small numbers, so the covariance does not lose digits to cancellation far from the origin, and
  statistics of different batches merge by addition (the map build is incremental).
- A voxel becomes a cell when n >= min_points. mean = ijk·r + Σl/n,
  cov = (Σ l lᵀ - Σl Σlᵀ / n) / (n - 1).
- Regularisation (Magnusson's eigenvalue clamp): with eigenvalues λ of cov, every λ_i is raised to at
  least max(eig_ratio · λ_max, eig_floor) and cov rebuilt from its eigenvectors. Flat patches (ground,
  walls) keep their shape but never become singular.
- Covariances are stored as the 6 upper-triangle entries (xx, xy, xz, yy, yz, zz).

All loops are numba kernels (a hash table for the voxels, a 3x3 Jacobi eigen-solver per cell); the output
order is the order in which voxels are first seen, so results are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

#: Voxel indices must lie in [-KEY_LIMIT, KEY_LIMIT) on every axis (21-bit packed keys).
KEY_LIMIT = 1 << 20
_KEY_BITS = 21
_HASH_MULT = -7046029254386353131  # 0x9E3779B97F4A7C15 as int64 (Fibonacci hashing)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@nb.njit(cache=True, inline="always")
def pack_key(ix, iy, iz):
    """Three voxel indices -> one non-negative int64 key (21 bits each)."""
    return ((ix + KEY_LIMIT) << (2 * _KEY_BITS)) | ((iy + KEY_LIMIT) << _KEY_BITS) | (iz + KEY_LIMIT)


@nb.njit(cache=True, inline="always")
def hash_slot(key, shift, mask):
    """Fibonacci hashing into a table of 2^b slots (mask = 2^b - 1, shift = 64 - b): the top b bits of
    key·φ⁻¹·2⁶⁴, which every key bit reaches (low bits alone would ignore the x index)."""
    return ((key * _HASH_MULT) >> shift) & mask


@nb.njit(cache=True)
def table_shift(table_cap):
    """The `shift` of hash_slot for a table of table_cap = 2^b slots: 64 - b."""
    b = 0
    c = table_cap
    while c > 1:
        c >>= 1
        b += 1
    return 64 - b


@nb.njit(cache=True)
def grow_stats(keys, ijk, cnt, s, ss, new_cap):  # pragma: no cover - numba
    """Copies of the voxel statistics arrays with room for new_cap voxels (the first len(keys) kept)."""
    m = keys.shape[0]
    k2 = np.empty(new_cap, np.int64)
    i2 = np.empty((new_cap, 3), np.int64)
    c2 = np.zeros(new_cap, np.int64)
    s2 = np.zeros((new_cap, 3))
    ss2 = np.zeros((new_cap, 6))
    k2[:m] = keys
    i2[:m] = ijk
    c2[:m] = cnt
    s2[:m] = s
    ss2[:m] = ss
    return k2, i2, c2, s2, ss2


@nb.njit(cache=True)
def rehash(keys, m, table_cap):  # pragma: no cover - numba
    """A fresh open-addressing table of table_cap slots (a power of 2) holding keys[:m] -> their index."""
    mask = table_cap - 1
    shift = table_shift(table_cap)
    table = np.full(table_cap, -1, np.int64)
    for c in range(m):
        slot = hash_slot(keys[c], shift, mask)
        while table[slot] >= 0:
            slot = (slot + 1) & mask
        table[slot] = c
    return table


@nb.njit(cache=True, inline="always")
def add_point_stats(c, lx, ly, lz, cnt, s, ss):  # pragma: no cover - numba
    """Add one point, at local coordinates (lx, ly, lz) m in its voxel, to voxel c's count, Σl and Σllᵀ.
    Inlined into the accumulation loops at numba IR level, so it costs no call."""
    cnt[c] += 1
    s[c, 0] += lx
    s[c, 1] += ly
    s[c, 2] += lz
    ss[c, 0] += lx * lx
    ss[c, 1] += lx * ly
    ss[c, 2] += lx * lz
    ss[c, 3] += ly * ly
    ss[c, 4] += ly * lz
    ss[c, 5] += lz * lz


@nb.njit(cache=True)
def _accumulate_hash(points, start, R, t, resolution, min_r2, max_r2, table, shift,
                     keys, ijk, cnt, s, ss, m):  # pragma: no cover - numba
    """Accumulate points[start:] until done or the cell arrays are full at a new voxel.
    Returns (index of the first point not accumulated, cells used, points dropped).
    (Growing the arrays inside this loop would keep LLVM from holding them in registers: 5x slower.)"""
    cap = keys.shape[0]
    mask = table.shape[0] - 1
    inv = 1.0 / resolution
    dropped = 0
    for k in range(start, points.shape[0]):
        px = np.float64(points[k, 0])
        py = np.float64(points[k, 1])
        pz = np.float64(points[k, 2])
        r2 = px * px + py * py + pz * pz
        if not (r2 >= min_r2 and r2 <= max_r2):  # also false for NaN
            if not np.isfinite(r2):
                dropped += 1
            continue
        x = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + t[0]
        y = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + t[1]
        z = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + t[2]
        fx = np.floor(x * inv)
        fy = np.floor(y * inv)
        fz = np.floor(z * inv)
        if (fx < -KEY_LIMIT or fx >= KEY_LIMIT or fy < -KEY_LIMIT or fy >= KEY_LIMIT
                or fz < -KEY_LIMIT or fz >= KEY_LIMIT):
            dropped += 1
            continue
        ix = np.int64(fx)
        iy = np.int64(fy)
        iz = np.int64(fz)
        key = pack_key(ix, iy, iz)
        slot = hash_slot(key, shift, mask)
        while True:
            c = table[slot]
            if c < 0:
                if m == cap:
                    return k, m, dropped
                c = m
                table[slot] = c
                keys[c] = key
                ijk[c, 0] = ix
                ijk[c, 1] = iy
                ijk[c, 2] = iz
                m += 1
                break
            if keys[c] == key:
                break
            slot = (slot + 1) & mask
        add_point_stats(c, x - fx * resolution, y - fy * resolution, z - fz * resolution, cnt, s, ss)
    return points.shape[0], m, dropped


@nb.njit(cache=True)
def voxel_stats(points, R, t, resolution, min_range, max_range):  # pragma: no cover - numba
    """Accumulate voxel statistics of `points` (N, 3), range-filtered in their own frame, then mapped by
    x -> R x + t into the frame the voxels live in.

    Returns keys (M,) int64, ijk (M, 3) int64, count (M,) int64, sum (M, 3) f8, sumsq (M, 6) f8
    (local coordinates, see the module docstring) and the number of points dropped as non-finite or
    outside the voxel key range. Memory grows with the number of voxels, not of points.
    """
    cap = 1024
    keys = np.empty(cap, np.int64)
    ijk = np.empty((cap, 3), np.int64)
    cnt = np.zeros(cap, np.int64)
    s = np.zeros((cap, 3))
    ss = np.zeros((cap, 6))
    table_cap = 4 * cap  # load factor <= 1/4
    table = np.full(table_cap, -1, np.int64)
    m = 0
    dropped = 0
    k = 0
    n = points.shape[0]
    while True:
        k, m, d = _accumulate_hash(points, k, R, t, resolution, min_range * min_range, max_range * max_range,
                                   table, table_shift(table_cap), keys, ijk, cnt, s, ss, m)
        dropped += d
        if k >= n:
            break
        cap *= 2
        keys, ijk, cnt, s, ss = grow_stats(keys, ijk, cnt, s, ss, cap)
        table_cap = 4 * cap
        table = rehash(keys, m, table_cap)
    return keys[:m].copy(), ijk[:m].copy(), cnt[:m].copy(), s[:m].copy(), ss[:m].copy(), dropped


@nb.njit(cache=True)
def _accumulate_dense(points, start, grid, resolution, offset, min_r2, max_r2,
                      ijk, cnt, s, ss, m):  # pragma: no cover - numba
    """Dense-grid twin of `_accumulate_hash` for points in their own frame (grid-relative ijk)."""
    nx, ny, nz = grid.shape
    cap = cnt.shape[0]
    inv = 1.0 / resolution
    o0 = offset[0]
    o1 = offset[1]
    o2 = offset[2]
    dropped = 0
    for k in range(start, points.shape[0]):
        x = np.float64(points[k, 0])
        y = np.float64(points[k, 1])
        z = np.float64(points[k, 2])
        r2 = x * x + y * y + z * z
        if not (r2 >= min_r2 and r2 <= max_r2):
            if not np.isfinite(r2):
                dropped += 1
            continue
        fx = np.floor(x * inv)
        fy = np.floor(y * inv)
        fz = np.floor(z * inv)
        gx = np.int64(fx) - o0
        gy = np.int64(fy) - o1
        gz = np.int64(fz) - o2
        if gx < 0 or gy < 0 or gz < 0 or gx >= nx or gy >= ny or gz >= nz:
            dropped += 1
            continue
        c = np.int64(grid[gx, gy, gz])
        if c < 0:
            if m == cap:
                return k, m, dropped
            c = m
            grid[gx, gy, gz] = c
            ijk[c, 0] = gx
            ijk[c, 1] = gy
            ijk[c, 2] = gz
            m += 1
        add_point_stats(c, x - fx * resolution, y - fy * resolution, z - fz * resolution, cnt, s, ss)
    return points.shape[0], m, dropped


@nb.njit(cache=True)
def voxel_stats_dense(points, grid, resolution, offset, min_range, max_range):  # pragma: no cover
    """`voxel_stats` for points in their own frame (a scan in base_link) with a reusable dense voxel
    grid instead of a hash table (about twice as fast for one scan). grid (nx, ny, nz) int32 filled with
    -1 covers voxels offset .. offset + shape - 1; it is all -1 again on return. Points outside it are
    dropped and counted with the non-finite ones.

    Returns ijk (M, 3) int64 (absolute voxel indices), count (M,), sum (M, 3), sumsq (M, 6), dropped.
    """
    cap = 2048
    keys = np.empty(cap, np.int64)  # unused here; keeps grow_stats' signature
    ijk = np.empty((cap, 3), np.int64)
    cnt = np.zeros(cap, np.int64)
    s = np.zeros((cap, 3))
    ss = np.zeros((cap, 6))
    m = 0
    dropped = 0
    k = 0
    n = points.shape[0]
    while True:
        k, m, d = _accumulate_dense(points, k, grid, resolution, offset, min_range * min_range,
                                    max_range * max_range, ijk, cnt, s, ss, m)
        dropped += d
        if k >= n:
            break
        cap *= 2
        keys, ijk, cnt, s, ss = grow_stats(keys, ijk, cnt, s, ss, cap)
    for c in range(m):
        grid[ijk[c, 0], ijk[c, 1], ijk[c, 2]] = -1
        ijk[c, 0] += offset[0]
        ijk[c, 1] += offset[1]
        ijk[c, 2] += offset[2]
    return ijk[:m].copy(), cnt[:m].copy(), s[:m].copy(), ss[:m].copy(), dropped


@nb.njit(cache=True)
def sym3_eig(A, V):  # pragma: no cover - numba
    """Cyclic Jacobi on a symmetric 3x3 `A` (overwritten: its diagonal becomes the eigenvalues);
    `V` receives the eigenvectors as columns. Deterministic, ~1e-15 relative accuracy."""
    for i in range(3):
        for j in range(3):
            V[i, j] = 1.0 if i == j else 0.0
    scale = abs(A[0, 0]) + abs(A[1, 1]) + abs(A[2, 2]) + 1e-300
    for _sweep in range(30):
        off = abs(A[0, 1]) + abs(A[0, 2]) + abs(A[1, 2])
        if off <= 1e-17 * scale:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = A[p, q]
                if abs(apq) <= 1e-300:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                tt = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    tt = -tt
                c = 1.0 / np.sqrt(tt * tt + 1.0)
                sn = tt * c
                A[p, p] -= tt * apq
                A[q, q] += tt * apq
                A[p, q] = 0.0
                A[q, p] = 0.0
                r = 3 - p - q  # the remaining index
                arp = A[r, p]
                arq = A[r, q]
                A[r, p] = c * arp - sn * arq
                A[p, r] = A[r, p]
                A[r, q] = c * arq + sn * arp
                A[q, r] = A[r, q]
                for k in range(3):
                    vkp = V[k, p]
                    vkq = V[k, q]
                    V[k, p] = c * vkp - sn * vkq
                    V[k, q] = sn * vkp + c * vkq


@nb.njit(cache=True)
def regularise_cov6(cov6, eig_ratio, eig_floor):  # pragma: no cover - numba
    """In place: clamp the eigenvalues of each (xx, xy, xz, yy, yz, zz) covariance row to at least
    max(eig_ratio · λ_max, eig_floor)."""
    A = np.empty((3, 3))
    V = np.empty((3, 3))
    w = np.empty(3)
    for k in range(cov6.shape[0]):
        A[0, 0] = cov6[k, 0]
        A[0, 1] = cov6[k, 1]
        A[0, 2] = cov6[k, 2]
        A[1, 1] = cov6[k, 3]
        A[1, 2] = cov6[k, 4]
        A[2, 2] = cov6[k, 5]
        A[1, 0] = A[0, 1]
        A[2, 0] = A[0, 2]
        A[2, 1] = A[1, 2]
        sym3_eig(A, V)
        lmax = max(A[0, 0], A[1, 1], A[2, 2])
        lo = max(eig_ratio * lmax, eig_floor)
        for i in range(3):
            w[i] = max(A[i, i], lo)
        # cov = V diag(w) V^T, upper triangle
        cov6[k, 0] = V[0, 0] * V[0, 0] * w[0] + V[0, 1] * V[0, 1] * w[1] + V[0, 2] * V[0, 2] * w[2]
        cov6[k, 1] = V[0, 0] * V[1, 0] * w[0] + V[0, 1] * V[1, 1] * w[1] + V[0, 2] * V[1, 2] * w[2]
        cov6[k, 2] = V[0, 0] * V[2, 0] * w[0] + V[0, 1] * V[2, 1] * w[1] + V[0, 2] * V[2, 2] * w[2]
        cov6[k, 3] = V[1, 0] * V[1, 0] * w[0] + V[1, 1] * V[1, 1] * w[1] + V[1, 2] * V[1, 2] * w[2]
        cov6[k, 4] = V[1, 0] * V[2, 0] * w[0] + V[1, 1] * V[2, 1] * w[1] + V[1, 2] * V[2, 2] * w[2]
        cov6[k, 5] = V[2, 0] * V[2, 0] * w[0] + V[2, 1] * V[2, 1] * w[1] + V[2, 2] * V[2, 2] * w[2]


@nb.njit(cache=True)
def finalise_stats(ijk, cnt, s, ss, resolution, min_points, eig_ratio, eig_floor):  # pragma: no cover
    """Voxel statistics -> (selected voxel indices (M,), means (M, 3), regularised covs (M, 6))."""
    n = cnt.shape[0]
    sel = np.empty(n, np.int64)
    m = 0
    for k in range(n):
        if cnt[k] >= min_points and cnt[k] >= 2:
            sel[m] = k
            m += 1
    sel = sel[:m].copy()
    mean = np.empty((m, 3))
    cov = np.empty((m, 6))
    for j in range(m):
        k = sel[j]
        c = np.float64(cnt[k])
        lx = s[k, 0] / c
        ly = s[k, 1] / c
        lz = s[k, 2] / c
        mean[j, 0] = ijk[k, 0] * resolution + lx
        mean[j, 1] = ijk[k, 1] * resolution + ly
        mean[j, 2] = ijk[k, 2] * resolution + lz
        d = 1.0 / (c - 1.0)
        cov[j, 0] = (ss[k, 0] - c * lx * lx) * d
        cov[j, 1] = (ss[k, 1] - c * lx * ly) * d
        cov[j, 2] = (ss[k, 2] - c * lx * lz) * d
        cov[j, 3] = (ss[k, 3] - c * ly * ly) * d
        cov[j, 4] = (ss[k, 4] - c * ly * lz) * d
        cov[j, 5] = (ss[k, 5] - c * lz * lz) * d
    regularise_cov6(cov, eig_ratio, eig_floor)
    return sel, mean, cov


@dataclass(frozen=True, eq=False)
class NdtCells:
    """A set of NDT cells in one frame.

    means (M, 3) f8 m; covs (M, 6) f8 m² (upper triangle xx, xy, xz, yy, yz, zz); counts (M,) int64
    points per cell; ijk (M, 3) int64 voxel indices; resolution m.
    """

    means: F64
    covs: F64
    counts: I64
    ijk: I64
    resolution: float

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def subset(self, idx: I64) -> NdtCells:
        return NdtCells(self.means[idx], self.covs[idx], self.counts[idx], self.ijk[idx], self.resolution)


def cov6_to_matrix(cov6: F64) -> F64:
    """(..., 6) upper triangles -> (..., 3, 3) symmetric matrices."""
    c = np.asarray(cov6, float)
    out = np.empty(c.shape[:-1] + (3, 3))
    out[..., 0, 0] = c[..., 0]
    out[..., 0, 1] = out[..., 1, 0] = c[..., 1]
    out[..., 0, 2] = out[..., 2, 0] = c[..., 2]
    out[..., 1, 1] = c[..., 3]
    out[..., 1, 2] = out[..., 2, 1] = c[..., 4]
    out[..., 2, 2] = c[..., 5]
    return out


def matrix_to_cov6(C: F64) -> F64:
    """(..., 3, 3) symmetric matrices -> (..., 6) upper triangles."""
    C = np.asarray(C, float)
    return np.stack([C[..., 0, 0], C[..., 0, 1], C[..., 0, 2], C[..., 1, 1], C[..., 1, 2], C[..., 2, 2]],
                    axis=-1)


def points_to_cells(points: NDArray[np.floating], resolution: float, *, min_points: int = 5,
                    eig_ratio: float = 0.01, eig_floor: float = 1e-4, min_range: float = 0.0,
                    max_range: float = np.inf, T: F64 | None = None) -> NdtCells:
    """Voxelise (N, 3) points into NDT cells (see the module docstring).

    Points are range-filtered in their own frame ([min_range, max_range] m from its origin), then mapped
    by T (4, 4) when given (e.g. T_map_base), and voxelised at `resolution` m in that frame.
    """
    pts = np.ascontiguousarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_to_cells: expected (N, 3) points, found shape {pts.shape}")
    Tm = np.eye(4) if T is None else np.asarray(T, float)
    _, ijk, cnt, s, ss, _ = voxel_stats(pts, np.ascontiguousarray(Tm[:3, :3]), np.ascontiguousarray(Tm[:3, 3]),
                                        float(resolution), float(min_range), float(max_range))
    sel, mean, cov = finalise_stats(ijk, cnt, s, ss, float(resolution), int(min_points), float(eig_ratio),
                                    float(eig_floor))
    return NdtCells(mean, cov, cnt[sel], ijk[sel], float(resolution))


class ScanVoxeliser:
    """Scan -> NDT cells for the filter, every update: a dense voxel grid in base_link reused between scans
    (twice as fast as the hash table), then an optional random subset of the eligible voxels (drawn with
    the caller's generator: deterministic), then mean and regularised covariance of the chosen ones only.

    The grid covers ±max_range horizontally and z ∈ [z_min, z_max] m; points outside are dropped.
    """

    def __init__(self, resolution: float, *, min_points: int = 5, eig_ratio: float = 0.01,
                 eig_floor: float = 1e-4, min_range: float = 1.5, max_range: float = 80.0,
                 z_min: float = -30.0, z_max: float = 40.0) -> None:
        self.resolution = float(resolution)
        self.min_points = int(min_points)
        self.eig_ratio = float(eig_ratio)
        self.eig_floor = float(eig_floor)
        self.min_range = float(min_range)
        self.max_range = float(max_range)
        h = int(np.ceil(max_range / resolution)) + 1
        zlo = int(np.floor(z_min / resolution))
        zhi = int(np.ceil(z_max / resolution))
        self.offset = np.array([-h, -h, zlo], np.int64)
        self.grid = np.full((2 * h, 2 * h, zhi - zlo), -1, np.int32)
        self.last_dropped = 0
        self.last_eligible = 0

    def cells(self, points_base: NDArray[np.floating], rng: np.random.Generator | None = None,
              max_cells: int | None = None) -> NdtCells:
        """NDT cells of one scan (N, 3) in base_link; at most max_cells of them (a uniform random subset
        of the voxels with >= min_points points) when max_cells is given."""
        pts = np.ascontiguousarray(points_base)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"ScanVoxeliser.cells: expected (N, 3) points, found shape {pts.shape}")
        ijk, cnt, s, ss, dropped = voxel_stats_dense(pts, self.grid, self.resolution, self.offset,
                                                     self.min_range, self.max_range)
        self.last_dropped = int(dropped)
        eligible = np.flatnonzero(cnt >= max(self.min_points, 2))
        self.last_eligible = len(eligible)
        if max_cells is not None and len(eligible) > max_cells:
            if rng is None:
                raise ValueError("ScanVoxeliser.cells: a subset needs a random generator")
            eligible = np.sort(rng.choice(eligible, size=max_cells, replace=False))
        ijk, cnt, s, ss = ijk[eligible], cnt[eligible], s[eligible], ss[eligible]
        _, mean, cov = finalise_stats(ijk, cnt, s, ss, self.resolution, 2, self.eig_ratio, self.eig_floor)
        return NdtCells(mean, cov, cnt, ijk, self.resolution)
