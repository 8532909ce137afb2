"""Learning curves of System 1 checkpoints: the validation median error against epochs and minutes.

    .venv/bin/python bench/gp_curves.py -o bench/gp_learning_curve.png A.pt=label B.pt=label ...

Reads the per-epoch history every checkpoint of `hyloc gp train` carries in its metadata (no recomputation);
a dotted line marks where stage 2 starts. Prints one JSON object per run (final and best validation median).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.gp_checkpoint import load_checkpoint


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--out", required=True, help="PNG to write")
    ap.add_argument("runs", nargs="+", metavar="MODEL=LABEL")
    args = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    summary = []
    for spec in args.runs:
        path, _, label = spec.partition("=")
        meta, _ = load_checkpoint(path)
        h = meta["history"]
        epochs = list(range(1, len(h) + 1))
        minutes = [e["minutes"] for e in h]
        val = [e.get("val_median_m", float("nan")) for e in h]
        s2 = next((i for i, e in enumerate(h) if e["stage"] == 2), None)
        for ax, x in zip(axes, (epochs, minutes), strict=True):
            (line,) = ax.plot(x, val, label=f"{label or path}: validation median (m)")
            if s2 is not None:
                ax.axvline(x[s2], color=line.get_color(), ls=":", lw=1)
        summary.append({"run": label or path, "epochs": len(h), "minutes": round(minutes[-1], 2) if h else 0.0,
                        "final_val_median_m": val[-1] if h else None,
                        "best_val_median_m": min(v for v in val if v == v) if h else None})
    axes[0].set_xlabel("epoch (stage 1 then stage 2; dotted: stage 2 starts)")
    axes[1].set_xlabel("minutes of training (wall clock, as logged)")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.set_ylabel("validation median error, m (log)")
    axes[0].legend(fontsize=7)
    fig.suptitle("System 1 learning curves (held-out training frames)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    for s in summary:
        print(json.dumps(s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
