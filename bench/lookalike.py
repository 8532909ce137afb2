"""Benchmark the look-alike check (services.mcl.lookalike): its CPU cost and how often it would refuse a right lock.

For scans drawn evenly over the test sessions of a world, at the true pose (ground truth, as a right lock would
be): the check's CPU time against one converging filter update in the same run (500 propagated + 500 seeds,
screened, the path the declaring updates take), and its margin at the truth, the score of the best place within
the radius minus the truth's own on the same cells. A margin over MclConfig.lookalike.margin there would refuse a
right declaration and one over −lead would withhold it, so its distribution is the right-lock side of their
calibration (the wrong-lock side is Table II's false `localised`). Scans where the truth scores under
localised_min_score are left out: a lock there is never declared, so never checked (the map does not cover the
place as the scan sees it). The truth's score is the best of a small search around ground truth (as the converged
set's best particle is), not ground truth itself, which the map's 1 m cells need not score best.

    .venv/bin/python bench/lookalike.py --data /tmp/yard/yard_world --map /tmp/yard/yard_map.npz [--scans 200] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine_info import machine
from common.geometry import make_transform
from common.nclt import NcltSession
from common.ndt_map import NdtMap
from common.splits import load_split
from services.mcl.config import MclConfig
from services.mcl.core import NdtMcl
from services.mcl.lookalike import lookalike_check
from services.mcl.ndt_score import resmoothed, scan_soa
from services.mcl.refine import pattern_search
from services.mcl.seeding import PosePrior


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="NCLT root (simulated or real)")
    ap.add_argument("--map", type=Path, required=True, help="its NDT map (hyloc map build)")
    ap.add_argument("--scans", type=int, default=200, help="scans, spread evenly over the test sessions")
    ap.add_argument("--radius-m", type=float, help="the search radius (default: MclConfig's)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    ndt_map = NdtMap.load(a.map)
    cfg = MclConfig(init="fixed")
    if a.radius_m is not None:
        cfg = cfg.model_copy(update={"lookalike": cfg.lookalike.model_copy(update={"radius_m": a.radius_m})})
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    tests = load_split(None).test
    per = max(1, a.scans // len(tests))
    margins, check_ms, update_ms, found_m = [], [], [], []
    undeclarable = 0
    by_session: dict[str, list[float]] = {}
    for date in tests:
        s = NcltSession.open(a.data, date)
        for k in np.linspace(20, len(s.stamps_ns) - 1, per).astype(int):
            pts = np.asarray(s.scan(int(k)).points_base, np.float32)
            G = s.T_map_base[k]
            cells = mcl.voxeliser.cells(pts, rng, cfg.score.max_scan_cells)
            if len(cells) == 0:
                continue
            soa = scan_soa(cells.means, cells.covs, 0.05, 0.0025)  # a tight lock's sharp score (SHARP_SMOOTHING_M)
            pos, R = pattern_search(mcl._score, resmoothed(soa, 0.0, 0.0), G[:3, :3], G[None, :3, 3])
            T = make_transform(R[0], pos[0])
            best = float(mcl._score(T[None, :3, :3], T[None, :3, 3], soa, len(cells))[0])
            t0 = time.thread_time()
            res = lookalike_check(mcl._score, soa, len(cells), T, best, cfg.lookalike,
                                  exclude_m=max(cfg.mode_radius_m, 2 * cfg.lookalike.step_m))
            check_ms.append(1e3 * (time.thread_time() - t0))
            if best < cfg.localised_min_score:  # a lock here could not be declared: no check would run
                undeclarable += 1
                continue
            margins.append(res.margin)
            by_session.setdefault(date, []).append(res.margin)
            if res.T_map_base is not None:
                found_m.append(float(np.linalg.norm(res.T_map_base[:2, 3] - G[:2, 3])))
            # one converging update (a fresh filter from a seed at the truth, then one more with its set)
            f = NdtMcl(ndt_map, cfg, np.random.default_rng(int(k)))
            prior = PosePrior.from_pose(G, np.diag(cfg.fixed_position_var), np.diag(cfg.orientation_var), 0)
            f.update(pts, int(s.stamps_ns[k]), s.T_odom_base[k], prior)
            t0 = time.thread_time()
            f.update(pts, int(s.stamps_ns[k]) + 1, s.T_odom_base[k], prior)
            update_ms.append(1e3 * (time.thread_time() - t0))
    m = np.asarray(margins)
    out = {
        "machine": machine(), "world": str(a.data), "scans": len(m), "margin_threshold": cfg.lookalike.margin,
        "scans_under_the_declaring_floor": undeclarable, "scans_timed": len(check_ms),
        "radius_m": cfg.lookalike.radius_m,
        "check_ms_median": float(np.median(check_ms)), "check_ms_p95": float(np.percentile(check_ms, 95)),
        "update_ms_median": float(np.median(update_ms)),
        "check_per_update": float(np.median(check_ms) / np.median(update_ms)),
        "margin_at_truth_median": float(np.median(m)), "margin_at_truth_p99": float(np.percentile(m, 99)),
        "margin_at_truth_max": float(np.max(m)),
        "would_refuse_right_lock": float(np.mean(m > cfg.lookalike.margin)),
        "would_withhold_right_lock": float(np.mean(m >= -cfg.lookalike.lead)),
        "per_session_max_margin": {d: float(np.max(v)) for d, v in by_session.items()},
        "best_place_distance_m_median": float(np.median(found_m)) if found_m else None,
    }
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"({undeclarable} scans left out: the truth scores under localised_min_score there)")
        print(f"look-alike check on {len(m)} scans of {a.data.name} (timed on all {len(check_ms)} drawn): "
              f"{out['check_ms_median']:.1f} ms median "
              f"(p95 {out['check_ms_p95']:.1f}) against one converging update {out['update_ms_median']:.1f} ms "
              f"(x{out['check_per_update']:.2f})")
        print(f"margin at the truth: median {out['margin_at_truth_median']:+.3f}, "
              f"p99 {out['margin_at_truth_p99']:+.3f}, max {out['margin_at_truth_max']:+.3f}; "
              f"over the threshold {cfg.lookalike.margin}: "
              f"{100 * out['would_refuse_right_lock']:.1f} % of scans; ambiguous (>= -{cfg.lookalike.lead}): "
              f"{100 * out['would_withhold_right_lock']:.1f} %")
        for d, v in out["per_session_max_margin"].items():
            print(f"  {d}: max margin {v:+.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
