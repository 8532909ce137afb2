"""The NDT distribution-to-distribution (D2D) likelihood of particles, as one batched kernel.

Score (Stoyanov et al. 2012, used as the NDT-MCL measurement model by Saarinen et al. 2013). For a
particle with pose T = (R, t) and every scan cell i (mean u_i, covariance C_i in base_link):
  m_i   = R u_i + t                          the scan cell in `map`
  j     = the map cell whose voxel contains m_i (none: the cell adds nothing; this is the sparse
          lookup of NDT-MCL, O(1) through the map's dense grid index)
  d     = m_i - μ_j,   S = R C_i Rᵀ + Σ_j + v_i I   (v_i = 0: the exact score; see scan_soa)
  s_i   = -d1 · exp(-d2/2 · dᵀ S⁻¹ d)
  score = Σ_i s_i
with Magnusson's constants for outlier ratio p_o at cell size r (PCL's NDT uses the same):
  c1 = 10 (1 - p_o), c2 = p_o / r³, d3 = -ln c2, d1 = -ln(c1 + c2) - d3,
  d2 = -2 ln((-ln(c1 e^(-1/2) + c2) - d3) / d1).
d1 < 0, so every matched cell adds a value in (0, -d1]: the score counts well-matched cells, softly.

Score -> weight (hyloc's choice, documented here and in the filter): the normalised score
s = score / (-d1 · n_cells) ∈ [0, 1] (the fraction of the scan explained), log w = (s - max s) / τ with a
temperature τ (ScoreConfig.temperature). τ sets how sharply one scan separates particles: a particle
explaining 1 % fewer cells gets e^(-0.01/τ) of the weight.

Implementation (chosen by measurement, see bench/mcl.py): a numba kernel over particles × scan cells in
one pass, float32 throughout (map means relative to the map's grid origin, so float32 stays at ~10 µm
anywhere on a campus), map cells gathered through the dense grid index. Scan and map cells are laid out as
structures of arrays and the loop over scan cells is branch-free (an out-of-map cell gathers cell 0 and
is masked; exp is a branch-free polynomial; error_model="numpy" drops the division-by-zero branch), so
LLVM vectorises it (8 float32 lanes with hardware gathers): 3x faster than the same loop scalar.
`score_reference` is the slow obvious float64 implementation the kernel is tested against; the memory
floor of the kernel (its gathers alone) is bench/score_floor.py.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np
from numba.core import config as nb_config
from numpy.typing import NDArray

from common.ndt_map import NdtLevel

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


def d2d_constants(resolution: float, outlier_ratio: float = 0.55) -> tuple[float, float]:
    """Magnusson's (d1, d2) for cell size `resolution` m and the outlier ratio (see module docstring)."""
    c1 = 10.0 * (1.0 - outlier_ratio)
    c2 = outlier_ratio / resolution**3
    d3 = -math.log(c2)
    d1 = -math.log(c1 + c2) - d3
    d2 = -2.0 * math.log((-math.log(c1 * math.exp(-0.5) + c2) - d3) / d1)
    return d1, d2


# Every kernel: njit(cache=True, fastmath=True, nogil=True, error_model="numpy"); error_model="numpy" drops
# the ZeroDivisionError branch on the division, which would stop vectorisation.


@nb.njit(inline="always", cache=True, fastmath=True, nogil=True, error_model="numpy")
def exp_neg(x):  # pragma: no cover - numba
    """exp(x) for float32 x <= 0, branch-free so it vectorises (numba has no vector exp without SVML):
    2^(x·log2 e) split into an integer power of two (a product of 6 selected constants) and e^-f,
    |f| <= ln2/2, by its degree-7 Taylor polynomial. Relative error < 1e-6 down to x = -30; below -30
    it returns exp(-30) (~1e-13: nothing a score can see)."""
    y = max(x, np.float32(-30.0)) * np.float32(-1.4426950408889634)
    k = np.floor(y + np.float32(0.5))
    f = (y - k) * np.float32(0.6931471805599453)
    p = np.float32(1.0) + f * (np.float32(-1.0) + f * (np.float32(0.5) + f * (
        np.float32(-1.0 / 6) + f * (np.float32(1.0 / 24) + f * (np.float32(-1.0 / 120) + f * (
            np.float32(1.0 / 720) + f * np.float32(-1.0 / 5040)))))))
    ki = np.int32(k)
    one = np.float32(1.0)
    sc = np.float32(0.5) if (ki & 1) else one
    sc *= np.float32(0.25) if (ki & 2) else one
    sc *= np.float32(0.0625) if (ki & 4) else one
    sc *= np.float32(0.00390625) if (ki & 8) else one
    sc *= np.float32(1.52587890625e-05) if (ki & 16) else one
    sc *= np.float32(2.3283064365386963e-10) if (ki & 32) else one
    return p * sc


@nb.njit(inline="always", cache=True, fastmath=True, nogil=True, error_model="numpy")
def _score_one(R, t, p, sc, grid, dims, offset, inv_res, mc, half_d2):  # pragma: no cover - numba
    """Σ_i exp(-d2/2 · q_i) of particle p over the scan cells (SoA) — see the module docstring.
    Inlined (20 % faster than a call): the serial and the parallel kernel are compiled separately, so they
    may differ in the last float32 bits (same thread count, same numbers)."""
    zero = np.int32(0)
    one = np.int32(1)
    two = np.float32(2.0)
    nx = dims[0]
    ny = dims[1]
    nz = dims[2]
    o0 = offset[0]
    o1 = offset[1]
    o2 = offset[2]
    sux = sc[0]
    suy = sc[1]
    suz = sc[2]
    sc0 = sc[3]
    sc1 = sc[4]
    sc2 = sc[5]
    sc3 = sc[6]
    sc4 = sc[7]
    sc5 = sc[8]
    sxv = sc[9]
    mux = mc[0]
    muy = mc[1]
    muz = mc[2]
    m0 = mc[3]
    m1 = mc[4]
    m2 = mc[5]
    m3 = mc[6]
    m4 = mc[7]
    m5 = mc[8]
    r00 = R[p, 0, 0]
    r01 = R[p, 0, 1]
    r02 = R[p, 0, 2]
    r10 = R[p, 1, 0]
    r11 = R[p, 1, 1]
    r12 = R[p, 1, 2]
    r20 = R[p, 2, 0]
    r21 = R[p, 2, 1]
    r22 = R[p, 2, 2]
    tx = t[p, 0]
    ty = t[p, 1]
    tz = t[p, 2]
    acc = np.float32(0.0)
    for i in range(sux.shape[0]):
        ux = sux[i]
        uy = suy[i]
        uz = suz[i]
        mx = r00 * ux + r01 * uy + r02 * uz + tx
        my = r10 * ux + r11 * uy + r12 * uz + ty
        mz = r20 * ux + r21 * uy + r22 * uz + tz
        gx = np.int32(np.floor(mx * inv_res)) - o0
        gy = np.int32(np.floor(my * inv_res)) - o1
        gz = np.int32(np.floor(mz * inv_res)) - o2
        inside = (gx >= zero) & (gx < nx) & (gy >= zero) & (gy < ny) & (gz >= zero) & (gz < nz)
        gx = min(max(gx, zero), nx - one)
        gy = min(max(gy, zero), ny - one)
        gz = min(max(gz, zero), nz - one)
        j = grid[(gx * ny + gy) * nz + gz]
        valid = inside & (j >= zero)
        j = max(j, zero)
        dx = mx - mux[j]
        dy = my - muy[j]
        dz = mz - muz[j]
        c0 = sc0[i]
        c1 = sc1[i]
        c2 = sc2[i]
        c3 = sc3[i]
        c4 = sc4[i]
        c5 = sc5[i]
        xv = sxv[i]
        # A = R C (the scan cell's covariance rotated into `map`: S = A Rᵀ + Σ_map)
        a00 = r00 * c0 + r01 * c1 + r02 * c2
        a01 = r00 * c1 + r01 * c3 + r02 * c4
        a02 = r00 * c2 + r01 * c4 + r02 * c5
        a10 = r10 * c0 + r11 * c1 + r12 * c2
        a11 = r10 * c1 + r11 * c3 + r12 * c4
        a12 = r10 * c2 + r11 * c4 + r12 * c5
        a20 = r20 * c0 + r21 * c1 + r22 * c2
        a21 = r20 * c1 + r21 * c3 + r22 * c4
        a22 = r20 * c2 + r21 * c4 + r22 * c5
        s00 = a00 * r00 + a01 * r01 + a02 * r02 + m0[j] + xv
        s01 = a00 * r10 + a01 * r11 + a02 * r12 + m1[j]
        s02 = a00 * r20 + a01 * r21 + a02 * r22 + m2[j]
        s11 = a10 * r10 + a11 * r11 + a12 * r12 + m3[j] + xv
        s12 = a10 * r20 + a11 * r21 + a12 * r22 + m4[j]
        s22 = a20 * r20 + a21 * r21 + a22 * r22 + m5[j] + xv
        # dᵀ S⁻¹ d through the adjugate of S
        i00 = s11 * s22 - s12 * s12
        i01 = s02 * s12 - s01 * s22
        i02 = s01 * s12 - s02 * s11
        i11 = s00 * s22 - s02 * s02
        i12 = s01 * s02 - s00 * s12
        i22 = s00 * s11 - s01 * s01
        det = s00 * i00 + s01 * i01 + s02 * i02
        q = (dx * (dx * i00 + two * (dy * i01 + dz * i02)) + dy * (dy * i11 + two * dz * i12)
             + dz * dz * i22) / det
        e = exp_neg(-half_d2 * q)
        acc += e if valid else np.float32(0.0)
    return acc


@nb.njit(cache=True, fastmath=True, nogil=True, error_model="numpy")
def score_kernel(R, t, sc, grid, dims, offset, inv_res, mc, d1, d2, out):  # pragma: no cover - numba
    """out[p] = D2D score of particle p (see the module docstring). Single-threaded.

    R (P, 3, 3) f4, t (P, 3) f4: T_map_base of the particles, translation relative to the map origin;
    sc (10, C) f4: scan cells in base_link as rows ux, uy, uz, cxx, cxy, cxz, cyy, cyz, czz and an extra
    variance v added to the diagonal of S (see scan_soa);
    grid (nx·ny·nz,) i4, dims (3,) i4, offset (3,) i4: the map's grid index, voxels relative to the
    origin; inv_res f4: 1 / map resolution; mc (9, M) f4: map cells as the same rows (means relative to
    the origin); d1, d2: D2D constants; out (P,) f8.
    """
    half_d2 = np.float32(0.5 * d2)
    for p in range(R.shape[0]):
        out[p] = -d1 * np.float64(_score_one(R, t, p, sc, grid, dims, offset, inv_res, mc, half_d2))


@nb.njit(parallel=True, cache=True, fastmath=True, nogil=True, error_model="numpy")
def score_kernel_parallel(R, t, sc, grid, dims, offset, inv_res, mc, d1, d2, out):  # pragma: no cover
    """`score_kernel` with particles spread over numba's threads. Each particle's sum is computed by one
    thread, so the numbers do not depend on the thread count; they agree with `score_kernel` to float32
    rounding (~1e-7 relative), not necessarily bit for bit (separately vectorised code)."""
    half_d2 = np.float32(0.5 * d2)
    for p in nb.prange(R.shape[0]):
        out[p] = -d1 * np.float64(_score_one(R, t, p, sc, grid, dims, offset, inv_res, mc, half_d2))


@dataclass(eq=False)
class ScoreMap:
    """A map level laid out for the kernel: SoA float32 cells relative to `origin` (small numbers keep
    float32 precise anywhere on a campus), flat int32 grid. Built once per map level."""

    resolution: float
    origin: F64  # (3,) m: the corner of voxel `offset` (grid-relative voxel 0)
    grid: NDArray[np.int32]
    dims: NDArray[np.int32]
    offset: NDArray[np.int32]
    mc: F32  # (9, M)

    @classmethod
    def from_level(cls, level: NdtLevel) -> ScoreMap:
        """The kernel layout of a map level, built once and kept in level.cache."""
        cached = level.cache.get("score_map")
        if isinstance(cached, ScoreMap):
            return cached
        idx = level.index
        origin = idx.offset.astype(np.float64) * level.resolution
        mc = np.empty((9, len(level)), np.float32)
        mc[0:3] = (level.means - origin).T
        mc[3:9] = level.covs.T
        smap = cls(level.resolution, origin, np.ascontiguousarray(idx.grid.ravel()),
                   np.asarray(idx.grid.shape, np.int32), np.zeros(3, np.int32), np.ascontiguousarray(mc))
        level.cache["score_map"] = smap
        return smap


def scan_soa(means: F64, covs6: F64, trans_std: float = 0.0, rot_std: float = 0.0) -> F32:
    """Scan cells (C, 3) means and (C, 6) covariances in base_link -> the kernel's (10, C) float32 rows:
    ux, uy, uz, cxx, cxy, cxz, cyy, cyz, czz, and v = trans_std² + rot_std²·|u|², an isotropic variance
    added to the diagonal of S: the particle's own pose uncertainty (trans_std m, rot_std rad) carried
    to the cell (a rotation error δθ moves a cell at range |u| by about |u|·δθ). Zero: the exact score."""
    m = np.asarray(means, np.float64)
    sc = np.empty((10, len(m)), np.float32)
    sc[0:3] = m.T
    sc[3:9] = np.asarray(covs6).T
    sc[9] = trans_std**2 + rot_std**2 * np.einsum("ij,ij->i", m, m)
    return sc


def resmoothed(sc: F32, trans_std: float, rot_std: float) -> F32:
    """The same scan cells (10, C) with another smoothing (row 9, see scan_soa): a new array, sc untouched."""
    out = np.array(sc, np.float32, order="C", copy=True)
    u = sc[0:3].astype(np.float64)
    u2 = np.einsum("ij,ij->j", u, u)
    out[9] = trans_std**2 + rot_std**2 * u2
    return out


def score_particles(R: F64, t: F64, sc: F32, smap: ScoreMap, d1: float, d2: float, threads: int = 1,
                    out: F64 | None = None) -> F64:
    """D2D scores (P,) f8 of particles T_map_base = (R (P, 3, 3), t (P, 3)) for scan cells `sc` (10, C).

    threads > 1 runs the parallel kernel on that many numba threads (numbers independent of the count,
    equal to the serial kernel's to float32 rounding)."""
    R32 = np.ascontiguousarray(R, np.float32)
    t32 = np.ascontiguousarray(np.asarray(t, np.float64) - smap.origin, np.float32)
    res = np.zeros(len(R32)) if out is None else out
    args = (R32, t32, sc, smap.grid, smap.dims, smap.offset, np.float32(1.0 / smap.resolution), smap.mc,
            float(d1), float(d2), res)
    if threads > 1:
        with warnings.catch_warnings():  # numba's note that it found no recent TBB (it uses another layer)
            warnings.filterwarnings("ignore", message=".*TBB.*", category=nb.NumbaWarning)
            prev = nb.get_num_threads()
            nb.set_num_threads(min(threads, int(nb_config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
            try:
                score_kernel_parallel(*args)
            finally:
                nb.set_num_threads(prev)
    else:
        score_kernel(*args)
    return res


def score_reference(R: F64, t: F64, scan_mu: F64, scan_cov6: F64, lookup: Callable[[NDArray[np.int64]], int],
                    map_mu: F64, map_cov6: F64, resolution: float, d1: float, d2: float,
                    extra_var: F64 | None = None) -> F64:
    """The slow obvious float64 implementation: one particle and one scan cell at a time.

    `lookup(ijk (3,) int) -> cell index or -1` finds the map cell of a voxel (e.g. GridIndex.lookup);
    extra_var (C,) the v_i of scan_soa (None: zeros)."""
    from common.ndt_cells import cov6_to_matrix

    out = np.zeros(len(R))
    Cs = cov6_to_matrix(scan_cov6)
    Cm = cov6_to_matrix(map_cov6)
    for p in range(len(R)):
        total = 0.0
        for i in range(len(scan_mu)):
            m = R[p] @ scan_mu[i] + t[p]
            j = int(lookup(np.floor(m / resolution).astype(np.int64)))
            if j < 0:
                continue
            d = m - map_mu[j]
            S = R[p] @ Cs[i] @ R[p].T + Cm[j]
            if extra_var is not None:
                S = S + extra_var[i] * np.eye(3)
            total += -d1 * math.exp(-0.5 * d2 * float(d @ np.linalg.solve(S, d)))
        out[p] = total
    return out

