"""Low-variance resampling and n_eff (services.mcl.resampling)."""

from __future__ import annotations

import numpy as np
import pytest

from services.mcl.resampling import effective_sample_size, low_variance_resample, normalise_log_weights


@pytest.mark.parametrize("seed", range(5))
def test_counts_are_floor_or_ceil_of_m_times_w(seed: int) -> None:
    rng = np.random.default_rng(seed)
    w = rng.gamma(0.5, size=300)
    w[rng.choice(300, 40, replace=False)] = 0.0  # dead particles
    w /= w.sum()
    m = 500
    idx = low_variance_resample(w, m, rng)
    counts = np.bincount(idx, minlength=len(w))
    assert counts.sum() == m and np.all(np.diff(idx) >= 0)
    assert np.all(counts >= np.floor(m * w) - 1e-9) and np.all(counts <= np.ceil(m * w) + 1e-9)
    assert np.all(counts[w == 0] == 0)


def test_mean_count_is_n_w_over_many_draws() -> None:
    rng = np.random.default_rng(1)
    w = np.array([0.5, 0.25, 0.125, 0.0625, 0.0625 - 1e-3, 1e-3])
    total = np.zeros(len(w))
    for _ in range(4000):
        total += np.bincount(low_variance_resample(w, 10, rng), minlength=len(w))
    np.testing.assert_allclose(total / 4000, 10 * w, atol=0.03)


def test_uniform_weights_keep_every_particle() -> None:
    rng = np.random.default_rng(2)
    for n in (1, 7, 500, 1000):
        np.testing.assert_array_equal(low_variance_resample(np.full(n, 1.0 / n), n, rng), np.arange(n))


def test_neff_and_log_weights() -> None:
    assert effective_sample_size(np.full(400, 1 / 400)) == pytest.approx(400)
    assert effective_sample_size(np.eye(1, 400)[0]) == pytest.approx(1)
    w = normalise_log_weights(np.array([-1000.0, -1000.0 + np.log(3.0)]))  # no underflow
    np.testing.assert_allclose(w, [0.25, 0.75])
    with pytest.raises(ValueError):
        low_variance_resample(np.zeros(0), 5, np.random.default_rng(0))
