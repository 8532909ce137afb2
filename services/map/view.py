"""A PNG of an NDT map seen from above: per column of cells the highest cell mean, coloured by height, with
the explored training positions drawn over it (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from common.ndt_map import NdtMap


def height_image(ndt_map: NdtMap, level: int = 0) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """(ny, nx) image of the highest cell mean z per (x, y) column (NaN: no cell), and its extent
    (x_min, x_max, y_min, y_max) in metres, for `imshow(origin="lower")`."""
    lv = ndt_map.levels[level]
    ij = lv.ijk[:, :2].astype(np.int64)
    lo = ij.min(axis=0)
    shape = ij.max(axis=0) - lo + 1
    img = np.full((int(shape[1]), int(shape[0])), -np.inf)
    np.maximum.at(img, (ij[:, 1] - lo[1], ij[:, 0] - lo[0]), lv.means[:, 2])
    img[~np.isfinite(img)] = np.nan
    r = lv.resolution
    return img, (lo[0] * r, (lo[0] + shape[0]) * r, lo[1] * r, (lo[1] + shape[1]) * r)


def render_top_view(ndt_map: NdtMap, path: str | Path, title: str | None = None) -> Path:
    """Write the top view PNG and return its path."""
    img, extent = height_image(ndt_map)
    lv = ndt_map.fine
    w = extent[1] - extent[0]
    h = extent[3] - extent[2]
    scale = 9.0 / max(w, h)
    fig, ax = plt.subplots(figsize=(max(4.0, w * scale) + 1.5, max(4.0, h * scale) + 0.8), dpi=120)
    im = ax.imshow(img, origin="lower", extent=extent, cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.8, label="highest cell mean z (m)")
    e = ndt_map.explored_positions
    if len(e):
        step = max(1, len(e) // 20000)
        ax.plot(e[::step, 0], e[::step, 1], ".", ms=0.6, color="red", label="explored training positions")
        ax.legend(loc="upper right", fontsize=7, markerscale=10)
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m, map)")
    ax.set_aspect("equal")
    ax.set_title(title or f"NDT map {ndt_map.world_id}: {len(lv)} cells at {lv.resolution:g} m")
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p)
    plt.close(fig)
    return p
