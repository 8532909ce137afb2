"""BEVs next to the ground-truth map at the same pose: what System 1 sees against what is there.

For a few scans of a session, left the BEV the `hyloc bev` node would publish (BevAccumulator over the last k
scans by odometry), right the NDT map's cell means around the ground-truth pose, moved into that base_link and
drawn by the same renderer (services.bev.render.render_bev). Printed figure: the agreement of the two
structures (share of the BEV's pixels 1 m or more above base_link that the map has within one pixel and
1 m of height), per frame and median — what
survives of the map in a live view (seasonal change, parked cars, shadows, range).

    .venv/bin/python bench/bev_vs_map.py --data DIR --map MAP [--session D] [--frames 4] [--png FILE] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine_info import machine
from common.geometry import invert_transform
from common.nclt import NcltSession
from common.ndt_map import NdtMap
from services.bev.config import BevConfig
from services.bev.core import BevAccumulator, render_bev


def map_view(ndt_map: NdtMap, T_map_base: NDArray[np.float64], cfg: BevConfig) -> NDArray[np.uint8]:
    """The map's cell means within the BEV window around T_map_base, in that base_link, rendered as a BEV."""
    m = ndt_map.fine.means
    near = np.max(np.abs(m[:, :2] - T_map_base[:2, 3]), axis=1) < 0.75 * cfg.size_m
    T = invert_transform(T_map_base)
    p = m[near] @ T[:3, :3].T + T[:3, 3]
    return render_bev(p.astype(np.float32), cfg)


def structure(image: NDArray[np.uint8], cfg: BevConfig, above_m: float = 1.0) -> NDArray[np.bool_]:
    """Pixels whose highest point is above_m or more above base_link: walls, trees, poles, cars (not ground)."""
    return image.astype(int) >= 1 + int((above_m - cfg.z_min_m) * 254.0 / (cfg.z_max_m - cfg.z_min_m))


def agreement(bev: NDArray[np.uint8], ref: NDArray[np.uint8], cfg: BevConfig, tol_m: float = 1.0) -> float:
    """Share of the BEV's structure pixels (`structure`) that the reference has too: a reference pixel within
    one pixel whose height is within tol_m. Ground is left out (the map has it everywhere)."""
    tol = tol_m * 254.0 / (cfg.z_max_m - cfg.z_min_m)
    b = structure(bev, cfg)
    r = ref.astype(float)
    r[ref == 0] = -1e9  # empty reference pixels match nothing
    ok = np.zeros_like(b)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            ok |= np.abs(np.roll(np.roll(r, dr, 0), dc, 1) - bev.astype(float)) <= tol
    return float((b & ok).sum() / max(int(b.sum()), 1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="NCLT root (simulated or real)")
    ap.add_argument("--map", required=True, help="NDT map of its training sessions (hyloc map build)")
    ap.add_argument("--session", default="2012-02-12", help="session to draw from")
    ap.add_argument("--frames", type=int, default=3, help="how many frames (evenly spaced)")
    ap.add_argument("--preset", default="small", choices=["small", "paper"], help="BEV preset")
    ap.add_argument("--png", default="bench/bev_vs_map.png", help="where to write the picture")
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures last")
    args = ap.parse_args()

    cfg = BevConfig.from_preset(args.preset)
    ndt_map = NdtMap.load(args.map)
    s = NcltSession.open(args.data, args.session)
    picks = set(np.linspace(cfg.k, len(s) - 1, args.frames).astype(int).tolist())
    acc = BevAccumulator(cfg)
    rows: list[tuple[int, NDArray[np.uint8], NDArray[np.uint8]]] = []
    off: list[float] = []  # the baseline: the same BEV against the map 5 m to the robot's left
    for i in range(max(picks) + 1):
        res = acc.update(int(s.stamps_ns[i]), s.scan(i).points_base, s.T_odom_base[i])
        if i in picks:
            rows.append((i, res.image, map_view(ndt_map, s.T_map_base[i], cfg)))
            T_off = s.T_map_base[i].copy()
            T_off[:3, 3] += 5.0 * T_off[:3, 1]
            off.append(agreement(res.image, map_view(ndt_map, T_off, cfg), cfg))
    figures: dict[str, Any] = {
        "session": args.session, "preset": args.preset, "machine": machine(),
        "frames": [{"scan": i, "agreement": agreement(b, m, cfg), "bev_structure": int(structure(b, cfg).sum()),
                    "map_structure": int(structure(m, cfg).sum())} for i, b, m in rows]}
    figures["median_agreement"] = float(np.median([f["agreement"] for f in figures["frames"]]))
    figures["median_agreement_5m_off"] = float(np.median(off))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(8, 4 * len(rows)))
    for (i, b, m), ax, f in zip(rows, np.atleast_2d(axes), figures["frames"], strict=True):
        ax[0].imshow(b, cmap="inferno", vmin=0, vmax=255)
        ax[0].set_title(f"{args.session} scan {i}: BEV of {cfg.k} scans", fontsize=9)
        ax[1].imshow(m, cmap="inferno", vmin=0, vmax=255)
        ax[1].set_title(f"NDT map at the true pose (agreement {100 * f['agreement']:.0f} %)", fontsize=9)
        for a in ax:
            a.set_xticks([])
            a.set_yticks([])
    fig.suptitle(f"{cfg.size_m:g} m window at {cfg.resolution_m:g} m/px; forward is up, left is left", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.png, dpi=60)
    plt.close(fig)
    for f in figures["frames"]:
        print(f"scan {f['scan']}: {100 * f['agreement']:.1f} % of the BEV's {f['bev_structure']} structure pixels "
              f"are in the map at the true pose ({f['map_structure']} map structure pixels)")
    print(f"median agreement {100 * figures['median_agreement']:.1f} % at the true pose, "
          f"{100 * figures['median_agreement_5m_off']:.1f} % 5 m to its left (baseline); picture {args.png}")
    if args.json:
        print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
