"""The deterministic pattern search over poses, and the estimate's refinement by it.

Why the refinement: while the set converges its score is smoothed (the annealed score, services.mcl.core) and
its particles are metres apart, so the weighted mean of its dominant mode sits 0.4–1 m from the truth for the
first updates even where the mode is the right one, and the published pose wanders across the 0.75 m success
radius for a few updates before the set has contracted (on the campus most of the successes not held were
that: bench/RESULTS.md, thirteenth session). The pose that explains the scan best near that mean is found in
about 0.5 ms: a pattern search from the mean on the exact score (coarse and smoothed first, so a mean within about a
metre climbs into the basin). The set is left as it is; only the published pose is the refined one, and only
where it explains noticeably more of the scan (MclConfig.refine_min_gain), so a converged set's mean, already
at the optimum to the search's finest step, stays the estimate. That gain is judged on the scan cells the search
did not score on (MclConfig.refine_held_out), so a bump that only its own cells show does not move the pose.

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


def _stencil(dims: int) -> tuple[F64, int]:
    """The pattern of steps -1, 0, 1 along each of dims axes (3^dims, dims) and the row of its zero step."""
    s = np.stack(np.meshgrid(*([np.array([-1.0, 0.0, 1.0])] * dims), indexing="ij"), -1).reshape(-1, dims)
    return s, int(np.flatnonzero(~s.any(axis=1))[0])


_STENCIL, _CENTRE = _stencil(4)  # (81, 4): x, y, z, yaw
_TILT_STENCIL, _TILT_CENTRE = _stencil(2)  # (9, 2): roll, pitch
#: the roll/pitch step of a round (tilt), as a share of its yaw step: 0.5° in the first round, 0.06° in the last
TILT_STEP = 0.25


def even_indices(n_cells: int, m: int) -> NDArray[np.intp]:
    """m of n_cells cell indices taken evenly (all of them when m >= n_cells)."""
    return np.arange(n_cells) if m >= n_cells else np.linspace(0, n_cells - 1, m).astype(np.intp)


def even_subset(soa: NDArray[np.float32], n_cells: int, m: int) -> NDArray[np.float32]:
    """m of the cells (10, m) taken evenly (the update's cells are already a random draw): no random numbers."""
    if m >= n_cells:
        return soa[:, :n_cells]
    return np.ascontiguousarray(soa[:, even_indices(n_cells, m)])


def attitudes(R0: F64, yaw: F64, tilt: F64 | None = None) -> F64:
    """Rz(yaw) · R0 · Ry(pitch) Rx(roll) for yaw offsets (K,) rad and body tilts (K, 2) rad (roll, pitch), or
    Rz(yaw) · R0 without tilts: (K, 3, 3)."""
    R = euler_to_matrix(0.0, 0.0, yaw) @ R0
    return np.asarray(R if tilt is None else R @ euler_to_matrix(tilt[:, 0], tilt[:, 1], 0.0))


def pattern_search(score: ScoreFn, soa: NDArray[np.float32], R0: F64, pos: F64, moves: int = 1,
                   tilt: bool = False) -> tuple[F64, F64]:
    """Refine places (K, 3) of attitude R0 (3, 3) at once. Each round (PATTERN_ROUNDS: steps and smoothing
    shrinking) moves every place to the best of the 3⁴ pattern (x, y, z, yaw) around it (itself included; the
    first on ties), and again, up to `moves` times in all, while a move still gained (a place that starts more
    than one step from the optimum reaches it in the round of that step instead of stopping one step short).
    With tilt, each move is followed by one over roll and pitch (the 3² pattern of TILT_STEP × the yaw step,
    about the body axes): the set's mean attitude is off by a few tenths of a degree while it converges, which
    at 40 m range is decimetres, and the x/y optimum with it (but on open ground it trades height for tilt:
    MclConfig.refine_tilt is off). Returns the positions (K, 3) and attitudes (K, 3, 3) (see attitudes)."""
    k = len(pos)
    # the tilts only where searched: the default search (every update's refinement, every look-alike check)
    # builds no tilt matrices
    pos, yaw, rp = np.array(pos, float), np.zeros(k), (np.zeros((k, 2)) if tilt else None)
    rows = np.arange(k)
    for sx, sz, sa, st, sr in PATTERN_ROUNDS:
        cells = resmoothed(soa, st, sr)
        step = _STENCIL * np.array([sx, sx, sz, sa])
        for _ in range(moves):
            p = (pos[:, None, :] + step[None, :, :3]).reshape(-1, 3)
            a = (yaw[:, None] + step[None, :, 3]).reshape(-1)
            Ra = attitudes(R0, a, None if rp is None else np.repeat(rp, len(step), axis=0))
            v = score(Ra, p, cells, cells.shape[1]).reshape(k, -1)
            j = np.argmax(v, axis=1)
            gained = v[rows, j] > v[:, _CENTRE]
            pos, yaw = p.reshape(k, -1, 3)[rows, j], a.reshape(k, -1)[rows, j]
            if rp is not None:
                m = len(_TILT_STENCIL)
                q = (rp[:, None, :] + TILT_STEP * sa * _TILT_STENCIL[None]).reshape(-1, 2)
                w = score(attitudes(R0, np.repeat(yaw, m), q), np.repeat(pos, m, axis=0), cells,
                          cells.shape[1]).reshape(k, -1)
                i = np.argmax(w, axis=1)
                gained |= w[rows, i] > w[:, _TILT_CENTRE]
                rp = q.reshape(k, -1, 2)[rows, i]
            if not gained.any():
                break
    return pos, attitudes(R0, yaw, rp)


#: the fewest cells the search left out that its gain is measured on (refine_pose's held_out); fewer: all cells
MIN_HELD_OUT = 64


def refine_pose(score: ScoreFn, soa: NDArray[np.float32], n_cells: int, T_map_base: F64,
                cells: int, moves: int = 1, tilt: bool = False, held_out: bool = False) -> tuple[F64, float]:
    """The pose (4, 4) the pattern search (moves, tilt: pattern_search) reaches from T_map_base (4, 4) on `cells`
    of the scan's cells (10, C), and its gain: how much more of the scan (exact score, a fraction) it explains
    than T_map_base does, on all n_cells cells, or with held_out on the cells the search did not see (at least
    MIN_HELD_OUT of them; else all). Why held out: the search picks the best of hundreds of poses on its cells, so
    its gain there is biased up; where the scan pins the pose only loosely (a street or a container aisle along
    the travel) a noise bump half a metre along it wins on those cells, and not on others. Without tilt roll and
    pitch stay T_map_base's."""
    R0 = T_map_base[:3, :3]
    searched = even_indices(n_cells, cells)
    pos, R = pattern_search(score, even_subset(soa, n_cells, cells), R0, T_map_base[None, :3, 3], moves, tilt)
    judged = soa[:, :n_cells]
    if held_out and n_cells - len(searched) >= MIN_HELD_OUT:
        left_out = np.ones(n_cells, bool)
        left_out[searched] = False
        judged = judged[:, left_out]
    exact = resmoothed(judged, 0.0, 0.0)  # a C-ordered copy
    s = score(np.concatenate([R, R0[None]]), np.concatenate([pos, T_map_base[None, :3, 3]]), exact,
              exact.shape[1])
    return make_transform(R[0], pos[0]), float(s[0] - s[1])
