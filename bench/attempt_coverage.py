"""How much of Table II's failure is the world's, not the method's: each attempt against the training coverage.

    .venv/bin/python bench/attempt_coverage.py --data /tmp/campus_world --attempts OUT/attempts.jsonl --json

An attempt is *covered* when, within its first --updates scans, the robot passes within --radius-m of a pose
some training session drove there, heading within --heading-deg of it (the training sessions' ground truth, one
pose per scan): a place System 1 was shown from that direction, and where the NDT map (built from those scans)
is complete. Uncovered attempts drive streets no training session drove that way for the whole window. Prints
per method the success rate over covered and uncovered attempts and the share of attempts covered, so a
method's failures split into "the place was never shown" and "it was, and the method still missed". Works on a
finished run's attempts.jsonl or on a running one's attempts.partial.jsonl. Kidnap attempts are left out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def read_outcomes(path: Path) -> list[dict[str, Any]]:
    """Outcome dicts of attempts.jsonl (one per line) or of a journal (a header, then {"outcome": ...} lines;
    a torn last line is skipped)."""
    out = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if "journal" in row:
            continue
        out.append(row.get("outcome", row))
    return out


def yaw_of(T: np.ndarray) -> np.ndarray:
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def covered(window_xy: np.ndarray, window_yaw: np.ndarray, tree: Any, train_yaw: np.ndarray, radius_m: float,
            heading_rad: float) -> bool:
    """Whether any pose of the window has a training pose within radius_m and heading_rad."""
    for near, yaw in zip(tree.query_ball_point(window_xy, radius_m), window_yaw, strict=True):
        if near and np.any(np.abs(np.angle(np.exp(1j * (train_yaw[near] - yaw)))) <= heading_rad):
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="NCLT root of the run")
    ap.add_argument("--attempts", required=True, help="attempts.jsonl or attempts.partial.jsonl of the run")
    ap.add_argument("--split", help="split file (default: the shipped paper split)")
    ap.add_argument("--updates", type=int, default=140, help="scans of an attempt's window (default 140)")
    ap.add_argument("--radius-m", type=float, default=5.0, help="covered: a training pose this near (default 5)")
    ap.add_argument("--heading-deg", type=float, default=30.0, help="... and heading this close (default 30)")
    ap.add_argument("--json", action="store_true", help="(the JSON object is always printed last)")
    args = ap.parse_args(argv)
    from scipy.spatial import cKDTree

    from common.nclt import NcltSession
    from common.splits import load_split

    split = load_split(args.split)
    train_T = np.concatenate([NcltSession.open(args.data, d).T_map_base for d in split.train])
    tree, train_yaw = cKDTree(train_T[:, :2, 3]), yaw_of(train_T)
    rows = [o for o in read_outcomes(Path(args.attempts)) if not o.get("kidnapped")]
    sessions = {d: NcltSession.open(args.data, d).T_map_base for d in sorted({o["session"] for o in rows})}
    cover: dict[int, bool] = {}
    for o in rows:
        if o["index"] not in cover:
            T = sessions[o["session"]][o["start"]:o["start"] + args.updates]
            cover[o["index"]] = covered(T[:, :2, 3], yaw_of(T), tree, train_yaw, args.radius_m,
                                        np.radians(args.heading_deg))
    doc: dict[str, Any] = {"attempts": len(cover), "covered_share": float(np.mean(list(cover.values()))),
                           "radius_m": args.radius_m, "heading_deg": args.heading_deg, "updates": args.updates,
                           "methods": {}}
    print(f"{len(cover)} attempts, {100 * doc['covered_share']:.1f} % covered (a training pose within "
          f"{args.radius_m:g} m and {args.heading_deg:g} deg within {args.updates} scans)")
    for m in dict.fromkeys(o["method"] for o in rows):
        mine = [o for o in rows if o["method"] == m]
        cov = [o for o in mine if cover[o["index"]]]
        unc = [o for o in mine if not cover[o["index"]]]
        fig = {"attempts": len(mine), "success_rate": float(np.mean([o["success"] for o in mine])),
               "covered": len(cov), "success_covered": float(np.mean([o["success"] for o in cov])) if cov else None,
               "uncovered": len(unc),
               "success_uncovered": float(np.mean([o["success"] for o in unc])) if unc else None,
               "failures_uncovered_share": (sum(not o["success"] for o in unc)
                                            / max(sum(not o["success"] for o in mine), 1))}
        doc["methods"][m] = fig
        sc, su = fig["success_covered"], fig["success_uncovered"]
        print(f"  {m:12s} {len(mine):5d} attempts: success {100 * fig['success_rate']:.1f} %, covered "
              f"{'-' if sc is None else f'{100 * sc:.1f} %'} of {len(cov)}, uncovered "
              f"{'-' if su is None else f'{100 * su:.1f} %'} of {len(unc)}; "
              f"{100 * fig['failures_uncovered_share']:.0f} % of its failures uncovered")
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
