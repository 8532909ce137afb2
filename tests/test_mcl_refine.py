"""The pattern search (services.mcl.refine) against a slow per-place reference, and the estimate's refinement
on a toy score with a known optimum (tests/toy_score.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import euler_to_matrix, matrix_to_euler
from services.mcl.ndt_score import resmoothed
from services.mcl.refine import PATTERN_ROUNDS, pattern_search, refine_pose
from tests.toy_score import cells, lock_at, peaks_score


def test_the_batched_pattern_search_equals_a_per_place_loop() -> None:
    """Each place's pattern search, done for all places at once, against the obvious loop: for one place,
    try the 81 neighbours of each round one by one and keep the best (first on ties)."""
    rng = np.random.default_rng(3)
    score = peaks_score([(3.3, -7.1, 0.2, 0.7), (-12.0, 4.0, -0.4, 0.8)])
    soa = cells(64)
    R0 = euler_to_matrix(0.0, 0.0, 0.1)
    starts = rng.uniform(-15, 15, (5, 3)) * [1, 1, 0]
    pos, yaw = pattern_search(score, soa, R0, starts)
    for i, s0 in enumerate(starts):
        q, b = s0.copy(), 0.0
        for sx, sz, sa, st, sr in PATTERN_ROUNDS:
            c = resmoothed(soa, st, sr)
            best_v, best_qb = -np.inf, (q, b)
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for dz in (-1, 0, 1):
                        for da in (-1, 0, 1):
                            qq = q + np.array([dx * sx, dy * sx, dz * sz])
                            bb = b + da * sa
                            v = score((euler_to_matrix(0.0, 0.0, bb) @ R0)[None], qq[None], c, c.shape[1])[0]
                            if v > best_v:
                                best_v, best_qb = v, (qq, bb)
            q, b = best_qb
        np.testing.assert_allclose(pos[i], q, atol=1e-9)
        assert yaw[i] == pytest.approx(b, abs=1e-12)


@pytest.mark.parametrize("dx, dy, dyaw_deg", [(0.7, -0.5, 3.0), (-0.9, 0.2, -2.0), (0.3, 0.8, 0.0)])
def test_a_mean_up_to_a_metre_off_refines_to_the_optimum_and_says_what_it_gains(dx: float, dy: float,
                                                                                 dyaw_deg: float) -> None:
    """A mode's mean 0.5–1 m and a few degrees off the optimum of the scan's score (a bump of 0.8 at an off-grid
    pose), on smoothed cells as a converging update has them: the refined pose is within 0.05 m and 0.3° of the
    optimum, and its gain is its exact score minus the mean's (a look-alike 21 m away is never reached)."""
    best = (12.37, -4.81, np.radians(47.0), 0.8)
    score = peaks_score([best, (12.37, 16.2, np.radians(47.0), 0.9)])
    soa = cells(200, smoothing=0.5)
    T0 = lock_at(best[0] + dx, best[1] + dy, best[2] + np.radians(dyaw_deg))
    T, gain = refine_pose(score, soa, soa.shape[1], T0, cells=128)
    assert np.linalg.norm(T[:3, 3] - [best[0], best[1], 0.0]) < 0.05
    assert abs(np.degrees(matrix_to_euler(T[None, :3, :3])[0, 2] - best[2])) < 0.3
    exact = resmoothed(soa, 0.0, 0.0)
    s = score(np.stack([T[:3, :3], T0[:3, :3]]), np.stack([T[:3, 3], T0[:3, 3]]), exact, exact.shape[1])
    assert gain == pytest.approx(s[0] - s[1], abs=1e-12)
    assert gain > 0.5 * best[3]  # the mean explains little of the scan on the exact score, the refined pose all


def test_a_pose_at_the_optimum_stays_there_with_no_gain() -> None:
    """At the optimum the search has nothing to gain: it stays within the finest step, gaining nothing."""
    score = peaks_score([(3.0, 4.0, 0.5, 0.7)])
    soa = cells(200, smoothing=0.05)
    T, gain = refine_pose(score, soa, soa.shape[1], lock_at(3.0, 4.0, 0.5), cells=64)
    assert np.linalg.norm(T[:3, 3] - [3.0, 4.0, 0.0]) <= 0.06 + 1e-9
    assert -1e-9 <= gain < 1e-3
