"""The pattern search (services.mcl.refine) against a slow per-place reference, and the estimate's refinement
on a toy score with a known optimum (tests/toy_score.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import euler_to_matrix, matrix_to_euler
from services.mcl.ndt_score import resmoothed
from services.mcl.refine import MIN_HELD_OUT, PATTERN_ROUNDS, TILT_STEP, even_indices, pattern_search, refine_pose
from tests.toy_score import cells, lock_at, peaks_score, tilted


def _slow_pattern_search(score, soa, R0, start, moves, tilt):  # type: ignore[no-untyped-def]
    """The obvious per-place loop of pattern_search: try the neighbours of each round one by one, keep the best
    (first on ties), again while the best beat staying; with tilt, the 3² roll/pitch pattern after each move."""
    q, b, rp = start.copy(), 0.0, np.zeros(2)

    def att(yaw: float, r: float, p: float):  # type: ignore[no-untyped-def]
        return euler_to_matrix(0.0, 0.0, yaw) @ R0 @ euler_to_matrix(r, p, 0.0)

    for sx, sz, sa, st, sr in PATTERN_ROUNDS:
        c = resmoothed(soa, st, sr)
        for _ in range(moves):
            here = score(att(b, *rp)[None], q[None], c, c.shape[1])[0]
            best_v, best_qb = -np.inf, (q, b)
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for dz in (-1, 0, 1):
                        for da in (-1, 0, 1):
                            qq = q + np.array([dx * sx, dy * sx, dz * sz])
                            bb = b + da * sa
                            v = score(att(bb, *rp)[None], qq[None], c, c.shape[1])[0]
                            if v > best_v:
                                best_v, best_qb = v, (qq, bb)
            gained = best_v > here
            q, b = best_qb
            if tilt:
                here = score(att(b, *rp)[None], q[None], c, c.shape[1])[0]
                best_t, best_rp = -np.inf, rp
                for dr in (-1, 0, 1):
                    for dp in (-1, 0, 1):
                        r2 = rp + TILT_STEP * sa * np.array([dr, dp])
                        v = score(att(b, *r2)[None], q[None], c, c.shape[1])[0]
                        if v > best_t:
                            best_t, best_rp = v, r2
                gained = gained or best_t > here
                rp = best_rp
            if not gained:
                break
    return q, att(b, *rp)


@pytest.mark.parametrize("moves, tilt", [(1, False), (3, False), (3, True)])
def test_the_batched_pattern_search_equals_a_per_place_loop(moves: int, tilt: bool) -> None:
    """Each place's pattern search, done for all places at once, against the obvious loop (one move per round,
    the original search; up to three while they gain; with the roll/pitch pattern)."""
    rng = np.random.default_rng(3)
    score = tilted(peaks_score([(3.3, -7.1, 0.2, 0.7), (-12.0, 4.0, -0.4, 0.8)]))
    soa = cells(64)
    R0 = euler_to_matrix(0.004, -0.003, 0.1)
    starts = rng.uniform(-15, 15, (5, 3)) * [1, 1, 0]
    starts[:2] = [[3.3 + 1.1, -7.1 - 0.9, 0.0], [-12.0 - 1.3, 4.0 + 0.4, 0.0]]  # near the peaks: moves that gain
    pos, R = pattern_search(score, soa, R0, starts, moves, tilt)
    for i, s0 in enumerate(starts):
        q, Rq = _slow_pattern_search(score, soa, R0, s0, moves, tilt)
        np.testing.assert_allclose(pos[i], q, atol=1e-9)
        np.testing.assert_allclose(R[i], Rq, atol=1e-12)


def test_more_moves_reach_a_peak_that_one_move_per_round_stops_short_of() -> None:
    """A mean 1.6 m off: one move per round can go 0.93 m at most; three while they gain reach the peak."""
    best = (5.0, 2.0, 0.3, 0.8)
    score = peaks_score([best])
    soa = cells(200, smoothing=0.5)
    T0 = lock_at(best[0] + 1.3, best[1] - 0.9, best[2])
    one, _ = refine_pose(score, soa, soa.shape[1], T0, cells=128)
    three, _ = refine_pose(score, soa, soa.shape[1], T0, cells=128, moves=3)
    assert np.linalg.norm(one[:3, 3] - [best[0], best[1], 0.0]) > 0.3
    assert np.linalg.norm(three[:3, 3] - [best[0], best[1], 0.0]) < 0.05


def test_the_tilt_search_finds_roll_and_pitch_that_the_mean_has_wrong() -> None:
    """On a score that also peaks in roll and pitch (0.4° and -0.3°, as a scan's far cells and the ground plane
    make it), a mean with level attitude refines to them with tilt, and keeps its level attitude without."""
    best = (5.0, 2.0, 0.3, 0.8)
    score = tilted(peaks_score([best]), roll=np.radians(0.4), pitch=np.radians(-0.3))
    soa = cells(200, smoothing=0.05)
    T0 = lock_at(best[0] + 0.2, best[1] - 0.1, best[2])
    flat, _ = refine_pose(score, soa, soa.shape[1], T0, cells=128, moves=3)
    T, gain = refine_pose(score, soa, soa.shape[1], T0, cells=128, moves=3, tilt=True)
    roll, pitch = np.degrees(matrix_to_euler(T[None, :3, :3])[0, :2])
    assert roll == pytest.approx(0.4, abs=0.07) and pitch == pytest.approx(-0.3, abs=0.07)
    np.testing.assert_allclose(matrix_to_euler(flat[None, :3, :3])[0, :2], 0.0, atol=1e-12)
    assert gain > 0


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


def _aisle_score(searched_x: np.ndarray, bump_x: float, others_pin_x: bool):  # type: ignore[no-untyped-def]
    """A scan along an aisle: every cell pins y (0.3 m wide); the cells whose x (row 0) is in searched_x also
    peak at x = bump_x (a noise bump half a metre along), the others are flat in x (others_pin_x: they peak
    at bump_x too, a real optimum). The score is the mean over the cells given, as the D2D score is."""

    def score(R, t, soa, n):  # type: ignore[no-untyped-def]
        bumped = np.isin(soa[0, :n], searched_x)
        fx = np.exp(-0.5 * (t[:, None, 0] - bump_x) ** 2 / 0.3**2)
        per_cell = np.where(bumped[None] | others_pin_x, fx, 1.0) * np.exp(-0.5 * t[:, None, 1] ** 2 / 0.3**2)
        return per_cell.mean(axis=1)

    return score


@pytest.mark.parametrize("real", [False, True])
def test_a_gain_only_the_searched_cells_see_is_refused_on_the_held_out_ones(real: bool) -> None:
    """Where the scan pins the pose only across the travel, a bump along it that only the cells the search scored
    on show wins there: judged on all cells it still gains (they include the searched ones), on the held-out
    cells it gains nothing. A real optimum (every cell peaks there) gains on the held-out cells as well."""
    soa = cells(200, smoothing=0.05)
    searched_x = soa[0, even_indices(200, 64)]
    score = _aisle_score(searched_x, 0.5, others_pin_x=real)
    T0 = lock_at(0.0, 0.0, 0.0)
    T_all, gain_all = refine_pose(score, soa, 200, T0, cells=64)
    T_out, gain_out = refine_pose(score, soa, 200, T0, cells=64, held_out=True)
    np.testing.assert_allclose(T_out, T_all)  # the search is the same; only the judge differs
    assert T_all[0, 3] == pytest.approx(0.5, abs=0.07)
    each = 1 - np.exp(-0.5 * (0.5 / 0.3) ** 2)  # what a cell peaking at the bump gains there: 0.75
    if real:
        assert gain_all == pytest.approx(each, abs=0.02) and gain_out == pytest.approx(each, abs=0.02)
    else:  # 64 of 200 cells gain: 0.24 on all of them, nothing on the 136 the search left out
        assert gain_all == pytest.approx(64 / 200 * each, abs=0.02) and abs(gain_out) < 1e-9


def test_too_few_held_out_cells_judge_on_all() -> None:
    """With fewer than MIN_HELD_OUT cells left out of the search, the gain is judged on all of them."""
    soa = cells(64 + MIN_HELD_OUT - 1, smoothing=0.05)
    n = soa.shape[1]
    score = _aisle_score(soa[0, even_indices(n, 64)], 0.5, others_pin_x=False)
    _, gain_all = refine_pose(score, soa, n, lock_at(0.0, 0.0, 0.0), cells=64)
    _, gain_out = refine_pose(score, soa, n, lock_at(0.0, 0.0, 0.0), cells=64, held_out=True)
    assert gain_out == gain_all > 0.1
