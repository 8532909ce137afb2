"""The look-alike check (services.mcl.lookalike) on a toy score with known peaks (tests/toy_score.py), and the
re-smoothing of scan cells against scan_soa (its pattern search: tests/test_mcl_refine.py)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from common.geometry import matrix_to_euler
from services.mcl.config import LookalikeConfig
from services.mcl.lookalike import _distinct_best, best_place, grid_offsets, lookalike_check
from services.mcl.ndt_score import resmoothed, scan_soa
from tests.toy_score import cells, lock_at, peaks_score

F64 = NDArray[np.float64]


def test_a_better_place_a_row_away_is_found_and_wins() -> None:
    """The lock on a bump of 0.6 at the origin; the truth 21 m across (a container row) at 0.8, its yaw 2° off
    and its position off the grid: the check finds it within 0.1 m and 0.5°, scores it on the update's own
    smoothing and says it wins by the difference."""
    truth = (0.37, 21.26, np.radians(32.0), 0.8)
    score = peaks_score([(0.0, 0.0, np.radians(30.0), 0.6), truth])
    soa = cells()
    T = lock_at(0.0, 0.0, np.radians(30.0))
    best = float(score(T[None, :3, :3], T[None, :3, 3], soa, soa.shape[1])[0])
    res = lookalike_check(score, soa, soa.shape[1], T, best, LookalikeConfig(), exclude_m=2.0)
    assert res.T_map_base is not None and res.wins(LookalikeConfig())
    assert np.linalg.norm(res.T_map_base[:2, 3] - truth[:2]) < 0.1
    assert abs(np.degrees(matrix_to_euler(res.T_map_base[None, :3, :3])[0, 2] - truth[2])) < 0.5
    assert res.margin == pytest.approx(res.score - best)
    assert res.score > 0.95 * truth[3]


def test_a_worse_look_alike_does_not_win_and_one_beyond_the_radius_is_not_seen() -> None:
    """A look-alike scoring less than the lock does not win; a better one 55 m away lies outside the 50 m
    search; the lock's own bump (within exclude_m) is never reported as a place."""
    soa = cells()
    T = lock_at(5.0, -3.0, 0.0)
    for far in [(5.0, 18.0, 0.0, 0.55), (60.0, -3.0, 0.0, 0.9)]:
        score = peaks_score([(5.0, -3.0, 0.0, 0.6), far])
        best = float(score(T[None, :3, :3], T[None, :3, 3], soa, soa.shape[1])[0])
        res = lookalike_check(score, soa, soa.shape[1], T, best, LookalikeConfig(), exclude_m=2.0)
        assert not res.wins(LookalikeConfig())
        assert res.T_map_base is not None and np.linalg.norm(res.T_map_base[:2, 3] - T[:2, 3]) > 2.0
    off = lookalike_check(peaks_score([(25.0, -3.0, 0.0, 0.9)]), soa, soa.shape[1], T, 0.6,
                          LookalikeConfig(radius_m=0.0), exclude_m=2.0)
    assert off.T_map_base is None and not off.wins(LookalikeConfig())


def test_the_truth_behind_a_lock_turned_180_degrees_is_found_with_the_turned_search_only() -> None:
    """The lock heads the wrong way along a row (the yard: a row explains a scan about as well driven the other
    way); the truth 8 m along, turned 180° from the lock, scores 0.8 against the lock's 0.6. Only the turned
    search sees it (the pattern search turns a place by a few degrees): it wins there and is found within 0.1 m
    and 0.5°; without it nothing beats the lock."""
    truth = (8.2, 1.1, np.radians(190.0), 0.8)
    score = peaks_score([(0.0, 0.0, np.radians(10.0), 0.6), truth])
    soa = cells()
    T = lock_at(0.0, 0.0, np.radians(10.0))
    res = lookalike_check(score, soa, soa.shape[1], T, 0.6, LookalikeConfig(), exclude_m=2.0)
    assert res.T_map_base is not None and res.wins(LookalikeConfig())
    assert np.linalg.norm(res.T_map_base[:2, 3] - truth[:2]) < 0.1
    yaw = matrix_to_euler(res.T_map_base[None, :3, :3])[0, 2]
    assert abs(np.degrees(np.angle(np.exp(1j * (yaw - truth[2]))))) < 0.5
    plain = lookalike_check(score, soa, soa.shape[1], T, 0.6, LookalikeConfig(turned=False), exclude_m=2.0)
    assert not plain.wins(LookalikeConfig())


def test_best_place_keeps_away_from_the_given_position() -> None:
    """Around a centre between two bumps, the best place is the higher bump; kept away from it, the lower one;
    kept away from both (or the search off), nothing."""
    score = peaks_score([(3.0, 0.0, 0.0, 0.9), (-3.0, 1.0, 0.0, 0.7)])
    soa = cells()
    T = lock_at(0.0, 0.0, 0.0)
    cfg = LookalikeConfig(radius_m=8.0)
    best, s = best_place(score, soa, soa.shape[1], T, cfg, 0.0, np.array([20.0, 0.0]), 1.5)
    assert best is not None and np.linalg.norm(best[:2, 3] - [3.0, 0.0]) < 0.1 and s > 0.85
    second, s2 = best_place(score, soa, soa.shape[1], T, cfg, 0.0, np.array([3.0, 0.0]), 1.5)
    assert second is not None and np.linalg.norm(second[:2, 3] - [-3.0, 1.0]) < 0.1 and 0.65 < s2 < s
    none, s3 = best_place(score, soa, soa.shape[1], T, cfg, 0.0, np.array([0.0, 0.5]), 9.5)
    assert none is None and np.isnan(s3)
    off, _ = best_place(score, soa, soa.shape[1], T, LookalikeConfig(radius_m=0.0), 0.0, np.array([20.0, 0.0]), 1.5)
    assert off is None


def test_grid_and_distinct_places() -> None:
    cfg = LookalikeConfig(radius_m=5.0, step_m=1.0)
    xy = grid_offsets(cfg, exclude_m=2.0)
    r = np.linalg.norm(xy, axis=1)
    assert r.max() <= 5.0 and r.min() > 2.0
    assert len(xy) == sum(2.0**2 < i * i + j * j <= 25.0 for i in range(-5, 6) for j in range(-5, 6))
    # two bumps: the best offsets of each 3 m square, best first; neighbours of a peak share its square
    s = -np.minimum(np.linalg.norm(xy - [4.0, 0.0], axis=1), np.linalg.norm(xy - [-4.0, 0.2], axis=1) + 0.5)
    picks = _distinct_best(xy, s, 2, 3.0)
    assert {tuple(xy[i]) for i in picks} == {(4.0, 0.0), (-4.0, 0.0)}


def test_resmoothed_equals_scan_soa_with_that_smoothing() -> None:
    rng = np.random.default_rng(1)
    means = rng.uniform(-40, 40, (50, 3))
    covs = np.tile([0.2, 0.01, 0.0, 0.3, 0.0, 0.05], (50, 1))
    base = scan_soa(means, covs, 0.1, 0.0)
    again = resmoothed(base, 0.5, 0.03)
    np.testing.assert_allclose(again, scan_soa(means, covs, 0.5, 0.03), rtol=1e-6)
    assert base[9, 0] == pytest.approx(0.01)  # the input is untouched
