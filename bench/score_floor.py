"""The memory floor of the D2D score kernel (services.mcl.ndt_score.score_kernel), for bench/mcl.py: the
same map-cell gathers with no D2D arithmetic. Benchmark-only, hence here and not in the service; it takes
the kernel's own layouts (ScoreMap, scan_soa), and tests/test_mcl_score.py checks it gathers what the
kernel gathers.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, fastmath=True, nogil=True, error_model="numpy")
def gather_floor(R, t, sc, grid, dims, offset, inv_res, mc, out):  # pragma: no cover - numba
    """The memory floor of `score_kernel`: the same lookups (scan cell -> map voxel -> grid -> the 9
    floats of the map cell) with no D2D arithmetic; out[p] = a checksum so nothing is optimised away."""
    zero = np.int32(0)
    one = np.int32(1)
    nx = dims[0]
    ny = dims[1]
    nz = dims[2]
    for p in range(R.shape[0]):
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
        for i in range(sc.shape[1]):
            ux = sc[0, i]
            uy = sc[1, i]
            uz = sc[2, i]
            mx = r00 * ux + r01 * uy + r02 * uz + tx
            my = r10 * ux + r11 * uy + r12 * uz + ty
            mz = r20 * ux + r21 * uy + r22 * uz + tz
            gx = min(max(np.int32(np.floor(mx * inv_res)) - offset[0], zero), nx - one)
            gy = min(max(np.int32(np.floor(my * inv_res)) - offset[1], zero), ny - one)
            gz = min(max(np.int32(np.floor(mz * inv_res)) - offset[2], zero), nz - one)
            j = max(grid[(gx * ny + gy) * nz + gz], zero)
            acc += (mc[0, j] + mc[1, j] + mc[2, j] + mc[3, j] + mc[4, j] + mc[5, j] + mc[6, j] + mc[7, j]
                    + mc[8, j])
        out[p] = acc
