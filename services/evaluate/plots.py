"""Figures of the evaluation (matplotlib, Agg, PNG): what people would rather look at than a table."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from services.evaluate.system1 import BIN_EDGES, WITHIN_M


def error_cdf_png(trans_m: NDArray[np.float64], sessions: NDArray[np.str_], path: Path, title: str) -> Path:
    """CDF of System 1's translation error per test session (log x), with the 5 m line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    for d in sorted(set(sessions.tolist())):
        e = np.sort(trans_m[sessions == d])
        ax.plot(np.maximum(e, 1e-3), np.arange(1, len(e) + 1) / len(e), label=f"{d} ({len(e)})")
    e = np.sort(trans_m)
    ax.plot(np.maximum(e, 1e-3), np.arange(1, len(e) + 1) / len(e), "k-", lw=2.5, label="all")
    ax.axvline(WITHIN_M, ls="--", color="grey")
    ax.set_xscale("log")
    ax.set_xlabel("translation error (m)")
    ax.set_ylabel("share of frames")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def error_vs_uncertainty_png(trans_m: NDArray[np.float64], variance: NDArray[np.float64], path: Path,
                             title: str) -> Path:
    """Translation error against the predicted uncertainty magnitude ‖σ²xyz‖₂ (Fig. 4's axis), with the bin
    medians: an informative uncertainty rises with the error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mag = np.linalg.norm(variance, axis=1)
    fig, ax = plt.subplots(figsize=(7.5, 5))
    ax.scatter(mag, np.maximum(trans_m, 1e-3), s=3, alpha=0.3, label="frames")
    mids, meds = [], []
    for lo, hi in itertools.pairwise(BIN_EDGES):
        sel = (mag >= lo) & (mag < hi)
        if sel.any():
            mids.append(lo + 2.5 if np.isfinite(hi) else max(lo + 2.5, float(np.median(mag[sel]))))
            meds.append(float(np.median(trans_m[sel])))
    ax.plot(mids, np.maximum(meds, 1e-3), "o-", color="tab:red", label="bin median")
    ax.set_yscale("log")
    ax.set_xlabel("predicted uncertainty ‖σ²x, σ²y, σ²z‖₂ (m²)")
    ax.set_ylabel("translation error (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
