"""Figures of the evaluation (matplotlib, Agg, PNG): what people would rather look at than a table."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from services.evaluate.system1 import BIN_EDGES, WITHIN_M

if TYPE_CHECKING:  # the attempt module loads torch; the figures only read its results
    from services.evaluate.attempt import Outcome


def _axes(width_in: float = 7.5) -> tuple[Any, Any]:
    """A figure of one axes (matplotlib's Agg backend: no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(width_in, 5))


def _save(fig: Any, ax: Any, path: Path, title: str, legend_size: float | None = 8,
          grid_axis: str = "both", empty_note: str = "nothing to draw") -> Path:
    """The common finish of every figure here: title, light grid, legend, PNG at 110 dpi; closes it. A figure
    with nothing drawn (e.g. a partial Table II with no success yet) says so on its face instead of a legend."""
    import matplotlib.pyplot as plt

    ax.set_title(title)
    ax.grid(alpha=0.3, axis=grid_axis)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**({} if legend_size is None else {"fontsize": legend_size}))
    else:
        ax.text(0.5, 0.5, empty_note, transform=ax.transAxes, ha="center", va="center", color="grey")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def error_cdf_png(trans_m: NDArray[np.float64], sessions: NDArray[np.str_], path: Path, title: str) -> Path:
    """CDF of System 1's translation error per test session (log x), with the 5 m line."""
    fig, ax = _axes()
    for d in sorted(set(sessions.tolist())):
        e = np.sort(trans_m[sessions == d])
        ax.plot(np.maximum(e, 1e-3), np.arange(1, len(e) + 1) / len(e), label=f"{d} ({len(e)})")
    e = np.sort(trans_m)
    ax.plot(np.maximum(e, 1e-3), np.arange(1, len(e) + 1) / len(e), "k-", lw=2.5, label="all")
    ax.axvline(WITHIN_M, ls="--", color="grey")
    ax.set_xscale("log")
    ax.set_xlabel("translation error (m)")
    ax.set_ylabel("share of frames")
    return _save(fig, ax, path, title)


def error_vs_uncertainty_png(trans_m: NDArray[np.float64], variance: NDArray[np.float64], path: Path,
                             title: str) -> Path:
    """Translation error against the predicted uncertainty magnitude ‖σ²xyz‖₂ (Fig. 4's axis), with the bin
    medians: an informative uncertainty rises with the error."""
    mag = np.linalg.norm(variance, axis=1)
    fig, ax = _axes()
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
    return _save(fig, ax, path, title, legend_size=None)


def time_per_session_png(outcomes: Sequence[Outcome], methods: Sequence[str], dates: Sequence[str], path: Path,
                         title: str) -> Path:
    """Table II's time to localise (CPU s, log y) per test session and method: each success a dot, the
    session's median a bar; the success share under each group (failures have no time)."""
    fig, ax = _axes(width_in=max(7.5, 1.2 * len(dates) * max(len(methods), 1) / 2))
    width = 0.8 / max(len(methods), 1)
    jitter = np.random.default_rng(0)  # fixed: the same figure for the same results
    for mi, m in enumerate(methods):
        for di, d in enumerate(dates):
            rows = [o for o in outcomes if o.method == m and o.session == d]
            t = np.asarray([o.time_s for o in rows if o.success and o.time_s is not None], np.float64)
            x = di + (mi - (len(methods) - 1) / 2) * width
            if len(t):
                ax.scatter(x + jitter.uniform(-0.3, 0.3, len(t)) * width, np.maximum(t, 1e-4), s=6, alpha=0.4,
                           color=f"C{mi}", label=m if di == 0 else None)
                ax.hlines(float(np.median(t)), x - 0.4 * width, x + 0.4 * width, color=f"C{mi}", lw=2.5)
            if rows:
                ax.annotate(f"{100 * len(t) / len(rows):.0f}%", (x, 0.02), xycoords=("data", "axes fraction"),
                            ha="center", fontsize=7, color=f"C{mi}")
    ax.set_xticks(range(len(dates)), list(dates), rotation=30)
    ax.set_yscale("log")
    ax.set_ylabel("CPU time to localise (s)")
    return _save(fig, ax, path, title, grid_axis="y", empty_note="no attempt localised")


def time_cdf_png(outcomes: Sequence[Outcome], methods: Sequence[str], path: Path, title: str,
                 success_m: float) -> Path:
    """CDF of the time to localise (to within success_m) per method over all its attempts (log x): failures are
    censored (they never arrive, so each curve ends flat at the method's success rate)."""
    fig, ax = _axes()
    every = [o.time_s for o in outcomes if o.success and o.time_s is not None]
    right = 2.0 * max(every) if every else 1.0  # each curve runs flat to here: the censored failures
    for mi, m in enumerate(methods):
        rows = [o for o in outcomes if o.method == m]
        t = np.sort(np.asarray([o.time_s for o in rows if o.success and o.time_s is not None], np.float64))
        if rows and len(t):
            ax.step(np.maximum(np.r_[t[0], t, right], 1e-4), np.r_[0, np.arange(1, len(t) + 1), len(t)] / len(rows),
                    where="post", color=f"C{mi}", label=f"{m} ({len(t)}/{len(rows)} within {success_m:g} m)")
    ax.set_xscale("log")
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("CPU time to localise (s)")
    ax.set_ylabel("share of attempts")
    return _save(fig, ax, path, title, empty_note="no attempt localised")
