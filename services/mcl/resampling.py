"""Resampling of a weighted particle set (low-variance / systematic, Thrun et al., Probabilistic
Robotics, Table 4.4) and the effective sample size.

Low-variance resampling draws ONE uniform number r ∈ [0, 1/M) and takes the particles at the cumulative
weights r, r + 1/M, ..., r + (M-1)/M: particle i is copied floor(M·w_i) or ceil(M·w_i) times (never
fewer or more), so its variance is the lowest possible, and equal weights keep every particle when M = N.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def normalise_log_weights(log_w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Weights (N,) summing to 1 from log weights (stable: shifts by the max first)."""
    lw = np.asarray(log_w, np.float64)
    w = np.exp(lw - lw.max())
    return w / w.sum()


def effective_sample_size(w: NDArray[np.float64]) -> float:
    """n_eff = 1 / Σ w_i² of normalised weights (N for equal weights, 1 for one particle)."""
    w = np.asarray(w, np.float64)
    return float(1.0 / np.sum(w * w))


def low_variance_resample(w: NDArray[np.float64], m: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """Indices (m,) of the particles to keep, for normalised weights w (N,). Sorted ascending."""
    w = np.asarray(w, np.float64)
    if w.ndim != 1 or len(w) == 0 or m < 1:
        raise ValueError(f"low_variance_resample: need weights (N>0,) and m >= 1, found {w.shape}, m={m}")
    c = np.cumsum(w)
    c /= c[-1]
    u = (rng.uniform(0.0, 1.0) + np.arange(m)) / m
    return np.minimum(np.searchsorted(c, u, side="right"), len(w) - 1).astype(np.int64)
