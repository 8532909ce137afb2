"""The look-alike check (services.mcl.lookalike) on a toy score with known peaks, its pattern search against a
slow per-place reference, and the re-smoothing of scan cells against scan_soa."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, make_transform, matrix_to_euler
from services.mcl.config import LookalikeConfig
from services.mcl.lookalike import PATTERN_ROUNDS, _distinct_best, grid_offsets, lookalike_check, pattern_search
from services.mcl.ndt_score import resmoothed, scan_soa

F64 = NDArray[np.float64]


def peaks_score(peaks: list[tuple[float, float, float, float]]):  # type: ignore[no-untyped-def]
    """A toy score over poses: the highest of Gaussian bumps (x, y, yaw, height) of width 0.4 m / 3° widened by
    the cells' smoothing (row 9 of the soa: a variance, as in the D2D score), like a scan's score over the map."""

    def score(R: F64, t: F64, soa: NDArray[np.float32], n: int) -> F64:
        v = float(np.mean(soa[9, :n]))
        yaw = matrix_to_euler(R)[:, 2]
        out = np.zeros(len(t))
        for x, y, a, h in peaks:
            d2 = ((t[:, 0] - x) ** 2 + (t[:, 1] - y) ** 2 + (t[:, 2] / 0.5) ** 2) / (0.16 + v)
            da = np.angle(np.exp(1j * (yaw - a))) / np.radians(3.0 + np.degrees(np.sqrt(v)))
            out = np.maximum(out, h * np.exp(-0.5 * (d2 + da**2)))
        return out

    return score


def cells(n: int = 200, smoothing: float = 0.05) -> NDArray[np.float32]:
    rng = np.random.default_rng(0)
    covs = np.tile([0.1, 0.0, 0.0, 0.1, 0.0, 0.1], (n, 1))
    return scan_soa(rng.uniform(-30, 30, (n, 3)), covs, smoothing, 0.0)


def lock_at(x: float, y: float, yaw: float) -> F64:
    return make_transform(euler_to_matrix(0.0, 0.0, yaw), np.array([x, y, 0.0]))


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
