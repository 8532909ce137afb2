"""The deterministic pattern search over poses, and the estimate's refinement by it.

Why the refinement: while the set converges its score is smoothed (the annealed score, services.mcl.core) and
its particles are metres apart, so the weighted mean of its dominant mode sits 0.4–1 m from the truth for the
first updates even where the mode is the right one, and the published pose wanders across the 0.75 m success
radius for a few updates before the set has contracted (on the campus most of the successes not held were
that: bench/RESULTS.md, thirteenth session). The pose that explains the scan best near that mean is found in
about 0.5 ms: a pattern search from the mean on the exact score (coarse and smoothed first, so a mean within about a
metre climbs into the basin). The set is left as it is; only the published pose is the refined one, and only
where it explains noticeably more of the scan (MclConfig.refine_min_gain), so a converged set's mean, already
at the optimum to the search's finest step, stays the estimate.

Deterministic on purpose (like the look-alike check, services.mcl.lookalike, which shares the search): it draws
no random numbers and moves no particle. The set feels it only through what starts from the published pose (the
mode kept by odometry, System 1's agreement test, the look-alike check), each of which it moves by under a metre.

    T, gain = refine_pose(score, soa, n_cells, T_mode, cells=128)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, make_transform
from services.mcl.ndt_score import resmoothed

F64 = NDArray[np.float64]
#: score(R (P, 3, 3), t (P, 3), soa (10, C), C) -> (P,) normalised scores (NdtMcl._score)
ScoreFn = Callable[[F64, F64, NDArray[np.float32], int], F64]

#: the pattern search's rounds: step in x, y (m), z (m), yaw (rad), and the smoothing the round scores with
#: (translation m, rotation rad): coarse and smoothed first, so a grid pose within ~1 m climbs into the basin
PATTERN_ROUNDS = ((0.5, 0.2, np.radians(2.0), 0.5, 0.03),
                  (0.25, 0.1, np.radians(1.0), 0.25, 0.015),
                  (0.12, 0.05, np.radians(0.5), 0.12, 0.008),
                  (0.06, 0.03, np.radians(0.25), 0.0, 0.0))
_STENCIL = np.stack(np.meshgrid(*([np.array([-1.0, 0.0, 1.0])] * 4), indexing="ij"), -1).reshape(-1, 4)  # (81, 4)


def even_subset(soa: NDArray[np.float32], n_cells: int, m: int) -> NDArray[np.float32]:
    """m of the cells (10, m) taken evenly (the update's cells are already a random draw): no random numbers."""
    if m >= n_cells:
        return soa[:, :n_cells]
    return np.ascontiguousarray(soa[:, np.linspace(0, n_cells - 1, m).astype(np.intp)])


def pattern_search(score: ScoreFn, soa: NDArray[np.float32], R0: F64, pos: F64) -> tuple[F64, F64]:
    """Refine places (K, 3) of attitude R0 (3, 3) at once: each round moves every place to the best of the 3⁴
    pattern (x, y, z, yaw) around it (itself included; the first on ties), steps and smoothing shrinking
    (PATTERN_ROUNDS). Returns the positions (K, 3) and yaw offsets (K,) rad (the attitudes are Rz(yaw) R0)."""
    k = len(pos)
    pos, yaw = np.array(pos, float), np.zeros(k)
    rows = np.arange(k)
    for sx, sz, sa, st, sr in PATTERN_ROUNDS:
        step = _STENCIL * np.array([sx, sx, sz, sa])
        p = (pos[:, None, :] + step[None, :, :3]).reshape(-1, 3)
        a = (yaw[:, None] + step[None, :, 3]).reshape(-1)
        cells = resmoothed(soa, st, sr)
        j = np.argmax(score(euler_to_matrix(0.0, 0.0, a) @ R0, p, cells, cells.shape[1]).reshape(k, len(step)), axis=1)
        pos, yaw = p.reshape(k, -1, 3)[rows, j], a.reshape(k, -1)[rows, j]
    return pos, yaw


def refine_pose(score: ScoreFn, soa: NDArray[np.float32], n_cells: int, T_map_base: F64,
                cells: int) -> tuple[F64, float]:
    """The pose (4, 4) the pattern search reaches from T_map_base (4, 4) on `cells` of the scan's cells (10, C),
    and its gain: how much more of the scan (exact score on all n_cells cells, a fraction) it explains than
    T_map_base does. Roll and pitch stay T_map_base's (the set's own are exact where the ground plane decides)."""
    R0 = T_map_base[:3, :3]
    pos, yaw = pattern_search(score, even_subset(soa, n_cells, cells), R0, T_map_base[None, :3, 3])
    R = euler_to_matrix(0.0, 0.0, yaw) @ R0
    exact = resmoothed(soa[:, :n_cells], 0.0, 0.0)
    s = score(np.concatenate([R, R0[None]]), np.concatenate([pos, T_map_base[None, :3, 3]]), exact, n_cells)
    return make_transform(R[0], pos[0]), float(s[0] - s[1])
