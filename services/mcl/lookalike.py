"""The look-alike check: before a lock is declared `localised`, search the ground around it for a pose that
explains the same scan better.

Why: among repeated structure (the yard's container rows, 21 m apart) the filter can converge on a look-alike
row, tight and with a good score, and System 1's vote (its errors are as large as the row spacing) cannot tell
the rows apart. The scan can: containers move between sessions and rows end differently, so at the true row the
exact score is higher (on the yard's wrong declarations by 0.06–0.16 of the scan, bench/RESULTS.md). The filter
never sees that, because once tight its particles only cover the look-alike. So the declaring update scores the
lock's pose shifted over a grid of offsets (a coarse, smoothed score on a few cells), refines the best places by
a deterministic pattern search and compares the best one's score with the lock's on the update's own cells and
smoothing (the pattern search is services.mcl.refine's, which refines the published estimate too). The lock
turned 180° is searched the same way (LookalikeConfig.turned): on the yard a row explains a scan about as well
driven the other way, and a turned lock 5-10 m off was declared. A place more than `margin` better wins: the
lock is not declared, and the set moves there.

The same search (best_place) looks for System 1's proposal around a prior component (NdtMcl._system1_competes).

Deterministic on purpose: it draws no random numbers (cells are taken evenly from the update's, the grid and the
pattern are fixed), so a filter whose declarations all pass behaves exactly as without the check.

    res = lookalike_check(score, soa, n_cells, T_lock, best, cfg.lookalike, exclude_m=2.0)
    res.wins(cfg.lookalike)  # a place better by more than the margin: res.T_map_base, res.margin

(what the filter does with the margin, including withholding ambiguous declarations: NdtMcl._check_lookalike)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, make_transform
from services.mcl.config import LookalikeConfig, PlaceSearchConfig
from services.mcl.ndt_score import resmoothed
from services.mcl.refine import ScoreFn, even_subset, pattern_search

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LookalikeResult:
    """The best place found away from the lock: T_map_base (4, 4) (None: none searched), its score on the
    update's cells (the lock's `best` is on the same), and the margin score − best."""

    T_map_base: F64 | None
    score: float
    margin: float

    @staticmethod
    def nothing() -> LookalikeResult:
        """No place searched (the check off, no cells, or nothing beyond the lock's basin)."""
        return LookalikeResult(None, float("nan"), float("nan"))

    def wins(self, cfg: LookalikeConfig) -> bool:
        return self.T_map_base is not None and self.margin > cfg.margin


def grid_offsets(cfg: PlaceSearchConfig, exclude_m: float) -> F64:
    """The x/y offsets (G, 2) m of the coarse search: a square grid of cfg.step_m within cfg.radius_m, without
    the lock's own basin (|offset| <= exclude_m)."""
    g = np.arange(-cfg.radius_m, cfg.radius_m + 1e-9, cfg.step_m)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    r2 = np.einsum("ij,ij->i", xy, xy)
    return xy[(r2 <= cfg.radius_m**2) & (r2 > exclude_m**2)]


def _distinct_best(xy: F64, s: F64, k: int, apart_m: float) -> NDArray[np.intp]:
    """Indices of up to k best-scoring offsets, one per apart_m × apart_m square (a cheap non-maximum
    suppression: neighbours of one peak share its square or the next)."""
    order = np.argsort(-s, kind="stable")
    cells = np.floor(xy[order] / apart_m).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)  # the best offset of each square
    return order[np.sort(first)[:k]]


def best_place(score: ScoreFn, soa: NDArray[np.float32], n_cells: int, T_centre: F64, cfg: PlaceSearchConfig,
               skip_m: float, away_xy: F64, away_m: float) -> tuple[F64 | None, float]:
    """The pose that explains the scan (cells `soa` (10, C) as the update scored them) best within cfg.radius_m
    of T_centre (4, 4) and farther than away_m from away_xy (2,) m: T_centre's attitude shifted over the grid
    (offsets within skip_m of the centre not searched), the best distinct places refined by pattern search and
    scored on `soa` itself. Returns (T_map_base (4, 4), score), or (None, nan) when no place is away."""
    if cfg.radius_m <= 0 or n_cells == 0:
        return None, float("nan")
    # 1. coarse: the centre's attitude shifted over the grid, smoothed by half a step, on a few cells
    xy = grid_offsets(cfg, skip_m)
    if len(xy) == 0:
        return None, float("nan")
    coarse = resmoothed(even_subset(soa, n_cells, cfg.coarse_cells), max(0.5 * cfg.step_m, 0.3), 0.03)
    t = T_centre[:3, 3] + np.column_stack([xy, np.zeros(len(xy))])
    R = np.broadcast_to(T_centre[:3, :3], (len(xy), 3, 3))
    s = score(np.ascontiguousarray(R), t, coarse, coarse.shape[1])
    picks = _distinct_best(xy, s, cfg.candidates, 3.0)
    # 2. refine every pick at once
    pos, Rk = pattern_search(score, even_subset(soa, n_cells, cfg.refine_cells), T_centre[:3, :3], t[picks])
    # 3. the refined places on the update's own cells and smoothing, away from away_xy
    final = score(Rk, pos, soa, n_cells)
    away = np.linalg.norm(pos[:, :2] - away_xy, axis=1) > away_m
    if not away.any():
        return None, float("nan")
    i = int(np.flatnonzero(away)[np.argmax(final[away])])
    return make_transform(Rk[i], pos[i]), float(final[i])


def lookalike_check(score: ScoreFn, soa: NDArray[np.float32], n_cells: int, T_lock: F64, best: float,
                    cfg: LookalikeConfig, exclude_m: float) -> LookalikeResult:
    """Search within cfg.radius_m of the lock T_lock (4, 4) for a pose that explains the scan (cells `soa`
    (10, C) as the update scored them, its best particle scoring `best`) better. Places within exclude_m of the
    lock are its own basin, not a look-alike; with cfg.turned the lock turned 180° is searched too, anywhere
    within the radius. Returns the best refined place (beyond exclude_m where it keeps the lock's heading)."""
    T, s = best_place(score, soa, n_cells, T_lock, cfg, exclude_m, T_lock[:2, 3], exclude_m)
    if cfg.turned:  # the lock turned 180°: another pose anywhere, at its own position too (the grid skips only its
        # exact centre, which the pattern search reaches from the neighbours)
        T_turned = make_transform(euler_to_matrix(0.0, 0.0, np.pi) @ T_lock[:3, :3], T_lock[:3, 3])
        T2, s2 = best_place(score, soa, n_cells, T_turned, cfg, 0.0, T_lock[:2, 3], -1.0)
        if T is None or s2 > s:
            T, s = T2, s2
    if T is None:
        return LookalikeResult.nothing()
    return LookalikeResult(T, s, s - best)
