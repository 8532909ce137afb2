"""Re-run chosen attempts of a Table II run and print what the filter did, update by update.

    cd DIR_THE_RUN_RAN_IN && /work/main/.venv/bin/python /work/main/bench/trace_attempt.py OUT 466,920
        [--method gp_multi] [--filter-seed S] [--config FILTER.json] [--far-m 20]

OUT is a `hyloc evaluate localisation` output folder; its table2.json says how the run was made (data, map,
model, filter, seeds: paths as given then, so run this from the same folder). Each attempt is planned and seeded
as in that run (`--filter-seed`: as `evaluate --filter-seed` draws it; `--config`: a JSON {"filter": {...}} of
MclConfig overrides on top of the run's), re-run in this process, and printed per update:

    n  frame  error (m)  dx dy dz (m)  yaw error (°)  status  spread (m)  yaw spread (°)  mode weight  score
    prior offset (σ)  seeds  | set share: within mode_radius_m (1.5 m) of the published pose, within --far-m
    of it, beyond

The set shares are of the particles after the update's resampling (so in proportion to their weights): where a
converging set's weight sits that is not in the published mode (bench/RESULTS.md, eighteenth session). The first
line per attempt gives its outcome, which equals the run's (the same seed, the same filter). Every method but
`sc` (its Scan Context database is not rebuilt here).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import deep_update
from common.geometry import matrix_to_euler
from common.splits import load_split
from services.evaluate.attempt import UpdateView, outcome
from services.evaluate.config import LocalisationEvalConfig
from services.evaluate.localisation import (
    SessionFrames,
    WorkerSetup,
    make_runner,
    planned_tasks,
)
from services.mcl.config import MclConfig


def set_shares(view: UpdateView, mode_radius_m: float, far_m: float) -> tuple[float, float, float]:
    """Shares of the filter's set within mode_radius_m of the estimate, within far_m, beyond (x/y distance)."""
    t = view.filter.t
    if view.estimate.T_map_base is None or not len(t):
        return float("nan"), float("nan"), float("nan")
    d = np.linalg.norm(t[:, :2] - view.estimate.T_map_base[:2, 3], axis=1)
    return float(np.mean(d <= mode_radius_m)), float(np.mean(d <= far_m)), float(np.mean(d > far_m))


def line(view: UpdateView, mode_radius_m: float, far_m: float) -> str:
    est, G = view.estimate, view.truth
    if est.T_map_base is None:
        where = f"{'inf':>7} {'':>20} {'':>6}"
    else:
        d = est.T_map_base[:3, 3] - G[:3, 3]
        where = (f"{np.linalg.norm(d):7.2f} {d[0]:+6.2f} {d[1]:+6.2f} {d[2]:+6.2f} "
                 f"{np.degrees(matrix_to_euler(G[:3, :3].T @ est.T_map_base[:3, :3])[2]):+6.1f}")
    near, within, beyond = set_shares(view, mode_radius_m, far_m)
    return (f"{view.n:3d} f{view.frame:<6d} {where} {est.status[:5]:5s} {est.spread_m:5.2f} "
            f"{est.yaw_spread_deg:5.1f} {est.mode_weight:4.2f} {est.score:5.3f} {est.prior_offset_sigma:6.2f} "
            f"{est.n_seeds:4d} | {near:4.2f} {within:4.2f} {beyond:4.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("out", type=Path, help="the run's output folder (table2.json, attempts.jsonl)")
    p.add_argument("attempts", help="attempt indices, e.g. 466,920")
    p.add_argument("--method", help="the method to re-run (default: the run's first)")
    p.add_argument("--filter-seed", type=int, help="draw the particles from this filter seed (evaluate's flag)")
    p.add_argument("--config", type=Path, help='JSON {"filter": {...}}: MclConfig overrides on top of the run\'s')
    p.add_argument("--far-m", type=float, default=20.0, help="the set share within / beyond this of the estimate")
    args = p.parse_args(argv)
    doc = json.loads((args.out / "table2.json").read_text())
    cfg = LocalisationEvalConfig.model_validate(doc["config"]["evaluate"])
    if args.filter_seed is not None:
        cfg = cfg.model_copy(update={"filter_seed": args.filter_seed})
    filter_json = cfg.filter.model_dump(mode="json")
    if args.config is not None:
        filter_json = deep_update(filter_json, json.loads(args.config.read_text()).get("filter", {}))
    filter_cfg = MclConfig.model_validate(filter_json)
    method = args.method or cfg.methods[0]
    wanted = {int(i) for i in args.attempts.split(",")}
    assert cfg.data is not None and cfg.map is not None
    if method == "sc":
        raise SystemExit("method sc: its Scan Context database is not rebuilt here; trace another method")
    multi = method.endswith("_multi")
    runner = make_runner(WorkerSetup(cfg.data, cfg.map, cfg.model if method != "uniform" else None,
                                     filter_cfg.model_dump_json(), None,
                                     cfg.components.model_dump_json() if multi else None, cfg.turned_choice))
    sessions = {d: SessionFrames(cfg.data, d) for d in load_split(cfg.split).test}
    # the BEV window (k scans) sets where attempts may start: the model's, as the run read it
    _, tasks = planned_tasks(cfg, sessions, runner.warmup_scans + 1)
    specs = [t for t in tasks if t.index in wanted and t.method == method]
    if not specs:
        raise SystemExit(f"{args.out}: no attempt {sorted(wanted)} of method {method} in that run's plan")
    lines: list[str] = []
    for spec in specs:
        lines.clear()
        rows = runner.run(spec, sessions[spec.session], cfg.max_updates,
                          observe=lambda v: lines.append(line(v, filter_cfg.mode_radius_m, args.far_m)))
        o = outcome(rows)
        print(f"== attempt {spec.index} {spec.session} start {spec.start} {method}: success {o.success} held {o.held} "
              f"updates to success {o.updates_to_success}, to localised {o.updates_to_localised}, "
              f"false localised {o.false_localised}")
        print("  n frame     error     dx     dy     dz    yaw stat. sprd  yspr  mw   score  off σ seeds | "
              f"mode <={args.far_m:g} m >{args.far_m:g} m")
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
