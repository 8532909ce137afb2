"""Study how the NDT-MCL filter localises from System 1-like seeds, offline and in process.

N attempts, each from a start frame drawn uniformly over a test session (with room for --updates after
it), run the filter (services.mcl.core.NdtMcl) for --updates scans with a seed per scan from noisy ground
truth (services.demo.gt_seeder.NoisyGroundTruth: σ 10 m in x, y, 0.5 m in z, 0.3 rad in yaw, new noise
per scan and attempt), in `fixed` mode by default (the paper's fixed covariance around the seed's mean).
Every attempt runs all its updates (not stopping at success), so that the status after success is seen.

Figures (the paper's Table II protocol, DESIGN §7 evaluate):
- success: the estimate's 3D position error < 0.75 m within --updates updates (140); "held": it stays
  < 0.75 m for the next 10 updates too;
- updates to success (median, mean, of the successes) and the filter's compute time to success;
- declared `localised` within the updates: all, and with the first declaration right (< 0.75 m: what a
  robot can act on);
- false `localised`: per attempt (any update with status `localised` while the error > 0.75 m; also the
  attempts whose first declaration was wrong) and per update (such updates / `localised` updates); and the
  converse, the attempts that declared `lost` while the estimate was < 0.75 m off;
- updates to a success that holds (the first update from which the error stays < 0.75 m for 10 more);
- tracking error after success (median, mean, p95 of the error over the updates after the first success),
  and the share of those updates that are `localised`;
- the update's compute time (mean; median while converging and while localised);
- the map-consistent score: the exact score at the ground-truth pose over the frames the attempts saw
  (median, p5), and MclConfig.localised_min_score as a fraction of its median (how to calibrate it).

--baseline also runs the same attempts (same starts, seeds and generators) with hyloc's two additions to
Algorithm 1 switched off (seed_candidates=1: plain seeds; localised_min_score=0: no absolute floor) and
prints the ratios. --trace FILE writes every update (error, status, score, spread, mode weight) of every
attempt as JSON, for studying the statuses. Same --seed, same data and config: the same figures.

    .venv/bin/python bench/localise.py --tiny /tmp/hyloc_loc_tiny --attempts 200 [--baseline]
    .venv/bin/python bench/localise.py --data /tmp/sim_small --map /tmp/lt/small_map.npz \\
        --sessions 2012-02-12 2012-04-29 --attempts 80 [--set score.temperature=0.05] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.progress import progress_bar

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine_info import machine

from common.nclt import NcltSession
from common.ndt_map import NdtMap
from services.demo.gt_seeder import NoisyGroundTruth
from services.mcl.config import MclConfig
from services.mcl.core import NdtMcl
from services.mcl.ndt_score import scan_soa
from services.mcl.seeding import PosePrior

SUCCESS_M = 0.75
HELD_UPDATES = 10


def parse_value(text: str) -> Any:
    """A --set value: JSON if it parses (numbers, lists, true/false), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def make_config(init: str, sets: list[str]) -> MclConfig:
    """MclConfig(init=...) with dotted overrides `key.sub=value`."""
    data: dict[str, Any] = {"init": init}
    for s in sets:
        key, _, value = s.partition("=")
        if not _:
            raise SystemExit(f"--set {s!r}: expected key=value")
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = parse_value(value)
    return MclConfig.model_validate(data)


class SessionFrames:
    """One test session: ground truth, odometry and scans (decoded on first use, kept)."""

    def __init__(self, root: Path, date: str) -> None:
        self.date = date
        self.session = NcltSession.open(root, date)
        self.T_map_base = self.session.T_map_base
        self.T_odom_base = self.session.T_odom_base
        self.stamps_ns = self.session.stamps_ns
        self._scans: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def scan(self, k: int) -> np.ndarray:
        if k not in self._scans:
            self._scans[k] = self.session.scan(k).points_base
        return self._scans[k]


def seed_for(seeder: NoisyGroundTruth, stamp_ns: int, T_map_base: np.ndarray) -> PosePrior:
    m = seeder.seed_for(int(stamp_ns), T_map_base)
    return PosePrior(np.array(m.position), np.array(m.position_cov), np.array(m.quaternion),
                np.array(m.orientation_cov), m.source_stamp_ns)


def run_attempt(ndt_map: NdtMap, cfg: MclConfig, frames: SessionFrames, start: int, n_updates: int,
                rng_seed: list[int], sigma_xy: float) -> dict[str, Any]:
    """One attempt: per-update error (m), status, score, spreads, mode weight, compute time (ms)."""
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(rng_seed))
    seeder = NoisyGroundTruth(ndt_map.world_id, sigma_xy_m=sigma_xy, seed=rng_seed[0] * 1_000_003 + rng_seed[1])
    rows: dict[str, list[Any]] = {k: [] for k in ("err", "status", "score", "spread", "yaw_spread",
                                                  "mode_weight", "prior_offset", "sharp", "ms")}
    for k in range(start, start + n_updates):
        G = frames.T_map_base[k]
        seed = seed_for(seeder, frames.stamps_ns[k], G) if cfg.init in ("gp", "fixed") else None
        est = mcl.update(frames.scan(k), int(frames.stamps_ns[k]), frames.T_odom_base[k], seed)
        err = float("inf") if est.T_map_base is None else float(np.linalg.norm(est.T_map_base[:3, 3] - G[:3, 3]))
        rows["err"].append(err)
        rows["status"].append(est.status)
        rows["score"].append(est.score)
        rows["spread"].append(est.spread_m)
        rows["yaw_spread"].append(est.yaw_spread_deg)
        rows["mode_weight"].append(est.mode_weight)
        rows["prior_offset"].append(est.prior_offset_sigma if np.isfinite(est.prior_offset_sigma) else None)
        rows["sharp"].append(est.sharp)
        rows["ms"].append(est.update_ms)
    return {"session": frames.date, "start": start, **rows}


def ground_truth_scores(ndt_map: NdtMap, cfg: MclConfig, frames: SessionFrames, ks: list[int]) -> list[float]:
    """The exact normalised score (fraction of the scan explained) at the ground-truth pose of frames ks,
    with the filter's own scan cells: the map-consistent score that localised_min_score is a fraction of."""
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(0))
    out = []
    for k in ks:
        cells = mcl.voxeliser.cells(frames.scan(k), mcl.rng, cfg.score.max_scan_cells)
        G = frames.T_map_base[k]
        out.append(float(mcl._score(G[None, :3, :3], G[None, :3, 3], scan_soa(cells.means, cells.covs),
                                    len(cells))[0]))
    return out


def summarise(attempts: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of the module docstring over a list of run_attempt results."""
    n = len(attempts)
    succ_updates, succ_ms, held, track, track_loc, held_updates = [], [], 0, [], [], []
    false_att, false_first, false_upd, loc_upd, declared, lost_right = 0, 0, 0, 0, 0, 0
    first_loc_updates = []
    for a in attempts:
        err = np.asarray(a["err"])
        loc = np.asarray(a["status"]) == "localised"
        ok = np.flatnonzero(err < SUCCESS_M)
        if len(ok):
            i = int(ok[0])
            succ_updates.append(i + 1)
            succ_ms.append(float(np.sum(a["ms"][: i + 1])))
            held += bool(np.all(err[i: i + 1 + HELD_UPDATES] < SUCCESS_M))
            track.extend(err[i + 1:].tolist())
            track_loc.extend(loc[i + 1:].tolist())
        # the first update from which the error stays < SUCCESS_M for HELD_UPDATES more (a success that holds)
        under = np.convolve((err < SUCCESS_M).astype(int), np.ones(HELD_UPDATES + 1, int), "valid")
        ok_held = np.flatnonzero(under == HELD_UPDATES + 1)
        if len(ok_held):
            held_updates.append(int(ok_held[0]) + 1)
        bad = loc & (err > SUCCESS_M)
        # `lost` declared while the estimate was right: a true lock thrown away
        lost_right += bool(np.any((np.asarray(a["status"]) == "lost") & (err < SUCCESS_M)))
        false_att += bool(bad.any())
        false_upd += int(bad.sum())
        loc_upd += int(loc.sum())
        if loc.any():
            j = int(np.flatnonzero(loc)[0])
            declared += 1
            first_loc_updates.append(j + 1)
            false_first += bool(err[j] > SUCCESS_M)
    tr = np.asarray(track)
    su = np.asarray(succ_updates, float)
    return {
        "attempts": n,
        "success_rate": len(succ_updates) / max(n, 1),
        "held_rate": held / max(n, 1),
        "updates_to_success_median": float(np.median(su)) if len(su) else None,
        "updates_to_success_mean": float(np.mean(su)) if len(su) else None,
        "updates_to_success_p90": float(np.percentile(su, 90)) if len(su) else None,
        "ms_to_success_median": float(np.median(succ_ms)) if succ_ms else None,
        "updates_to_held_median": float(np.median(held_updates)) if held_updates else None,
        "updates_to_held_mean": float(np.mean(held_updates)) if held_updates else None,
        "declared_localised_rate": declared / max(n, 1),
        "declared_correctly_rate": (declared - false_first) / max(n, 1),
        "updates_to_localised_median": float(np.median(first_loc_updates)) if first_loc_updates else None,
        "false_localised_attempt_rate": false_att / max(n, 1),
        "false_first_declaration_rate": false_first / max(n, 1),
        "false_localised_update_rate": false_upd / max(loc_upd, 1),
        "false_localised_updates": false_upd,
        "lost_while_right_attempt_rate": lost_right / max(n, 1),
        "localised_updates": loc_upd,
        "tracking_error_median_m": float(np.median(tr)) if len(tr) else None,
        "tracking_error_mean_m": float(np.mean(tr)) if len(tr) else None,
        "tracking_error_p95_m": float(np.percentile(tr, 95)) if len(tr) else None,
        "localised_share_after_success": float(np.mean(track_loc)) if track_loc else None,
        "update_ms_mean": float(np.mean(np.concatenate([a["ms"] for a in attempts]))) if attempts else None,
        **{f"update_ms_median_{st}": _median_ms(attempts, st) for st in ("converging", "localised")},
    }


def _median_ms(attempts: list[dict[str, Any]], status: str) -> float | None:
    ms = [m for a in attempts for m, s in zip(a["ms"], a["status"], strict=True) if s == status]
    return float(np.median(ms)) if ms else None


def print_table(name: str, s: dict[str, Any]) -> None:
    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    print(f"{name}: {s['attempts']} attempts")
    print(f"  success (< {SUCCESS_M} m within the updates) {100 * s['success_rate']:.1f} %, "
          f"held {100 * s['held_rate']:.1f} %")
    print(f"  updates to success: median {f(s['updates_to_success_median'], '.0f')}, "
          f"mean {f(s['updates_to_success_mean'], '.1f')}, p90 {f(s['updates_to_success_p90'], '.0f')}; "
          f"compute to success median {f(s['ms_to_success_median'], '.0f')} ms")
    print(f"  updates to a success that holds {HELD_UPDATES} more: median {f(s['updates_to_held_median'], '.0f')}, "
          f"mean {f(s['updates_to_held_mean'], '.1f')}")
    print(f"  declared localised {100 * s['declared_localised_rate']:.1f} % of attempts, first declaration right "
          f"{100 * s['declared_correctly_rate']:.1f} % (median after {f(s['updates_to_localised_median'], '.0f')} "
          f"updates)")
    print(f"  false localised: {100 * s['false_localised_attempt_rate']:.1f} % of attempts "
          f"(first declaration wrong {100 * s['false_first_declaration_rate']:.1f} %), "
          f"{100 * s['false_localised_update_rate']:.2f} % of localised updates "
          f"({s['false_localised_updates']} of {s['localised_updates']}); `lost` while < {SUCCESS_M} m off "
          f"in {100 * s['lost_while_right_attempt_rate']:.1f} % of attempts")
    print(f"  tracking after success: median {f(s['tracking_error_median_m'], '.3f')} m, "
          f"mean {f(s['tracking_error_mean_m'], '.3f')} m, p95 {f(s['tracking_error_p95_m'], '.3f')} m; "
          f"localised {100 * (s['localised_share_after_success'] or 0):.1f} % of those updates")
    print(f"  update time mean {f(s['update_ms_mean'], '.2f')} ms, median converging "
          f"{f(s['update_ms_median_converging'], '.2f')} ms, localised {f(s['update_ms_median_localised'], '.2f')} ms")
    if "gt_score_median" in s:
        print(f"  exact score at ground truth (map-consistent): median {s['gt_score_median']:.3f}, "
              f"p5 {s['gt_score_p5']:.3f}; localised_min_score = {s['min_score_fraction']:.2f} x the median")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, help="NCLT root (simulated or real)")
    p.add_argument("--map", type=Path, help="NDT map file (hyloc map build)")
    p.add_argument("--tiny", type=Path, metavar="DIR",
                   help="use (make once) the tests' tiny simulated world in DIR (tests/mcl_fixtures.py)")
    p.add_argument("--sessions", nargs="+", help="test sessions (default: the tiny world's, or 2012-02-12)")
    p.add_argument("--attempts", type=int, default=40, help="attempts in all, spread evenly over the sessions")
    p.add_argument("--updates", type=int, default=140, help="updates per attempt (the paper's 140)")
    p.add_argument("--start-frame", type=int, metavar="K",
                   help="start every attempt at frame K (default: drawn uniformly per attempt)")
    p.add_argument("--init", default="fixed", choices=("fixed", "gp"), help="filter mode (seeds from noisy GT)")
    p.add_argument("--sigma-xy", type=float, default=10.0, help="seed noise σ in x, y (m)")
    p.add_argument("--seed", type=int, default=0, help="start frames, seeds and the filter's generator")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="MclConfig override, dotted (score.temperature=0.05); repeatable")
    p.add_argument("--baseline", action="store_true",
                   help="also run the attempts with seed_candidates=1 localised_min_score=0 and print ratios")
    p.add_argument("--trace", type=Path, help="write every update of every attempt here (JSON)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print one JSON object of figures last")
    args = p.parse_args(argv)

    if args.tiny is not None:
        from tests.mcl_fixtures import SIM_TEST, make_tiny_sim

        tiny = make_tiny_sim(args.tiny)
        root, map_path = tiny.root, tiny.map_path
        sessions = args.sessions or list(SIM_TEST)
    else:
        if args.data is None or args.map is None:
            p.error("give --tiny DIR, or --data and --map")
        root, map_path = args.data, args.map
        sessions = args.sessions or ["2012-02-12"]
    cfg = make_config(args.init, args.set)
    ndt_map = NdtMap.load(map_path)
    info = machine("numpy", "numba")

    rng = np.random.default_rng(args.seed)
    plan: list[tuple[str, int, int]] = []  # (session, start, attempt index)
    frames = {d: SessionFrames(root, d) for d in sessions}
    for i in range(args.attempts):
        d = sessions[i % len(sessions)]
        hi = len(frames[d]) - args.updates
        if hi <= 0:
            raise SystemExit(f"{d}: {len(frames[d])} frames, fewer than --updates {args.updates}")
        start = int(rng.integers(0, hi + 1))
        plan.append((d, start if args.start_frame is None else min(args.start_frame, hi), i))

    def run_all(c: MclConfig) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for d in sessions:  # one session at a time (its decoded scans kept, then dropped)
            for _, start, i in progress_bar([x for x in plan if x[0] == d], desc=d, disable=args.no_progress):
                a = run_attempt(ndt_map, c, frames[d], start, args.updates, [args.seed, i], args.sigma_xy)
                a["attempt"] = i
                out.append(a)
            frames[d]._scans.clear()
        return sorted(out, key=lambda a: a["attempt"])

    t0 = time.perf_counter()
    results = run_all(cfg)
    wall = time.perf_counter() - t0
    gt: dict[str, list[float]] = {}
    for d in sessions:  # the map-consistent score over the frames the attempts saw
        ks = sorted({k for a in results if a["session"] == d for k in range(a["start"], a["start"] + args.updates)})
        gt[d] = ground_truth_scores(ndt_map, cfg, frames[d], ks)
        frames[d]._scans.clear()

    def figures_of(res: list[dict[str, Any]], c: MclConfig) -> dict[str, Any]:
        def with_gt(s: dict[str, Any], scores: list[float]) -> dict[str, Any]:
            med = float(np.median(scores))
            return {**s, "gt_score_median": med, "gt_score_p5": float(np.percentile(scores, 5)),
                    "min_score_fraction": c.localised_min_score / med}

        fig = {"all": with_gt(summarise(res), [x for v in gt.values() for x in v])}
        for d in sessions:
            fig[d] = with_gt(summarise([a for a in res if a["session"] == d]), gt[d])
        return fig

    def print_figures(fig: dict[str, Any]) -> None:
        for name, s in fig.items():
            if not (name == "all" and len(sessions) == 1):
                print_table(name, s)

    figures = figures_of(results, cfg)
    print(f"bench/localise.py: map {map_path} ({ndt_map.world_id}), data {root}, init {cfg.init}, "
          f"seeds noisy ground truth σxy {args.sigma_xy} m, {args.updates} updates per attempt, seed {args.seed}")
    if args.set:
        print(f"  overrides: {' '.join(args.set)}")
    print_figures(figures)
    out: dict[str, Any] = {"bench": "localise", "map": str(map_path), "data": str(root), "sessions": sessions,
                           "attempts": args.attempts, "updates": args.updates, "seed": args.seed,
                           "sigma_xy_m": args.sigma_xy, "overrides": args.set,
                           "config": cfg.model_dump(mode="json"), "figures": figures, "wall_s": wall,
                           "machine": info}
    if args.baseline:
        base_cfg = cfg.model_copy(update={"seed_candidates": 1, "localised_min_score": 0.0})
        base = figures_of(run_all(base_cfg), base_cfg)
        print("baseline (seed_candidates=1, localised_min_score=0), the same attempts:")
        print_figures(base)
        a, b = figures["all"], base["all"]
        ratios = {k: (b[k] / a[k] if a.get(k) and b.get(k) is not None else None)
                  for k in ("updates_to_success_median", "updates_to_success_mean", "updates_to_held_median",
                            "ms_to_success_median", "update_ms_median_converging")}
        print("  baseline / this: " + ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items() if v is not None))
        print(f"  success {100 * b['success_rate']:.1f} -> {100 * a['success_rate']:.1f} %, false localised "
              f"{100 * b['false_localised_attempt_rate']:.1f} -> {100 * a['false_localised_attempt_rate']:.1f} % of "
              f"attempts, {100 * b['false_localised_update_rate']:.2f} -> {100 * a['false_localised_update_rate']:.2f} "
              f"% of localised updates")
        out["baseline"] = {"overrides": ["seed_candidates=1", "localised_min_score=0"], "figures": base,
                           "ratios_baseline_over_this": ratios}
    print(f"wall {wall:.1f} s (this config); machine {info['cpu']} ({info['nproc']} cpus, load "
          f"{info['loadavg_at_start']})")
    if args.trace is not None:
        args.trace.write_text(json.dumps(results))
        print(f"trace: {args.trace}")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
