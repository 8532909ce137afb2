"""Draw the multimodal System 1's components (issue 12) for a few ambiguous test frames, on the map.

    .venv/bin/python bench/seed_components.py --data /tmp/campus_world --model MODEL -o bench/seed_components.png

For every `--stride`-th scan of the test sessions the model's components are computed as `gp serve --multimodal`
makes them; the frames shown are the ambiguous ones — at least 3 components and the GP's own mean more than
`--gp-off-m` from the truth — preferring those where some component is right. Each panel: the training
trajectory (the place bank's positions, grey), the components as 2σ ellipses (opacity by weight, the weight
written beside), the GP's mean (x) and the true pose (star, with its heading). Prints one JSON object with
the frames drawn and their figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="NCLT root the model was trained on")
    ap.add_argument("--model", required=True, help="System 1 model with a place bank (hyloc gp bank)")
    ap.add_argument("--split", help="split file (default: the shipped paper split)")
    ap.add_argument("--cache", help="BEV frame cache (default: bev_cache/ beside the model)")
    ap.add_argument("--stride", type=int, default=8, help="every stride-th test scan (default 8)")
    ap.add_argument("--panels", type=int, default=4, help="frames to draw (default 4)")
    ap.add_argument("--gp-off-m", type=float, default=10.0, help="an ambiguous frame's GP mean is this far off")
    ap.add_argument("-o", "--out", default="bench/seed_components.png", help="PNG to write")
    ap.add_argument("--json", action="store_true", help="(the JSON object is always printed last)")
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from matplotlib.patches import Ellipse

    from common.splits import load_split, world_id
    from services.bev.config import BevConfig
    from services.gp.dataset import build_frames, centre_crop
    from services.gp.multimodal import MultimodalConfig, frame_components, load_place_bank
    from services.gp.train import load_model

    torch.set_num_threads(1)
    split = load_split(args.split)
    world = world_id(args.data, split)
    net, meta = load_model(args.model)
    bank = load_place_bank(args.model, net.cfg.feature_dim)
    if bank is None:
        print(f"{args.model}: no place bank (hyloc gp bank --model {args.model} --data {args.data})", file=sys.stderr)
        return 1
    bev = BevConfig.model_validate(meta["bev_config"])
    crop = int(meta["config"]["crop_px"])
    cache = Path(args.cache) if args.cache else Path(args.model).parent / "bev_cache"
    frames = build_frames(args.data, split.test, bev, world, args.stride, cache)
    cfg = MultimodalConfig()
    comps = frame_components(net, frames.images, crop, bank, cfg, bev.resolution_m)
    with torch.no_grad():
        gp = net.predict(torch.from_numpy(np.ascontiguousarray(centre_crop(frames.images, crop)))[:, None]).position
    gp_pos = gp.double().numpy()
    truth = frames.T_map_base[:, :3, 3]
    gp_err = np.linalg.norm(gp_pos - truth, axis=1)
    best = np.array([min(np.linalg.norm(c.position - truth[i]) for c in cs) for i, cs in enumerate(comps)])
    n_comp = np.array([len(cs) for cs in comps])
    ambiguous = np.flatnonzero((n_comp >= 3) & (gp_err > args.gp_off_m))
    order = ambiguous[np.argsort(best[ambiguous] >= 5.0, kind="stable")]  # right ones first, in time order
    picks = order[np.linspace(0, max(len(order) // 2 - 1, 0), min(args.panels, len(order))).astype(int)] \
        if len(order) else np.array([], int)
    fig, axes = plt.subplots(1, max(len(picks), 1), figsize=(4.2 * max(len(picks), 1), 4.4), squeeze=False)
    drawn = []
    for ax, i in zip(axes[0], picks, strict=False):
        cs = comps[i]
        pts = np.concatenate([[c.position[:2] for c in cs], [gp_pos[i, :2], truth[i, :2]]])
        lo, hi = pts.min(0) - 25, pts.max(0) + 25
        span = max(hi - lo)
        mid = (lo + hi) / 2
        lo, hi = mid - span / 2, mid + span / 2
        inside = np.all((bank.positions[:, :2] >= lo) & (bank.positions[:, :2] <= hi), axis=1)
        ax.scatter(*bank.positions[inside, :2].T, s=1, c="0.75", label="training trajectory (bank)")
        for k, c in enumerate(cs):
            w, v = np.linalg.eigh(c.position_cov[:2, :2])
            angle = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
            ax.add_patch(Ellipse(tuple(c.position[:2]), 4 * np.sqrt(w[1]), 4 * np.sqrt(w[0]), angle=angle,
                                 color="tab:blue", alpha=0.2 + 0.7 * c.weight, lw=0))
            ax.annotate(f"{c.weight:.2f}", c.position[:2], fontsize=8, ha="center", va="center",
                        color="black" if k else "darkred")
        ax.plot(*gp_pos[i, :2], "x", color="tab:orange", ms=9, mew=2, label="GP mean")
        R = frames.T_map_base[i, :3, :3]
        ax.plot(*truth[i, :2], "*", color="tab:green", ms=14, label="truth")
        ax.arrow(truth[i, 0], truth[i, 1], 6 * R[0, 0], 6 * R[1, 0], width=0.6, color="tab:green")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        d = frames.dates[int(frames.session[i])]
        ax.set_title(f"{d} scan {int(frames.index[i])}\nGP mean {gp_err[i]:.0f} m off, best component "
                     f"{best[i]:.1f} m", fontsize=9)
        drawn.append({"session": d, "scan": int(frames.index[i]), "components": len(cs),
                      "weights": [round(c.weight, 3) for c in cs], "gp_error_m": float(gp_err[i]),
                      "best_component_m": float(best[i]), "heaviest_m": float(np.linalg.norm(cs[0].position -
                                                                                          truth[i]))})
    axes[0][0].legend(loc="lower left", fontsize=7)
    fig.suptitle(f"Multimodal System 1 on {Path(args.data).name}: components (2σ, opacity = weight)", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(json.dumps({"frames": len(frames), "ambiguous": len(ambiguous),
                      "ambiguous_with_a_right_component": int(np.sum(best[ambiguous] < 5.0)), "drawn": drawn,
                      "png": args.out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
