"""`hyloc evaluate system1|...`: the paper's evaluation protocol (DESIGN §7 evaluate, §8 output files)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.cli_support import add_common_arguments, maybe_dump, resolve_config, run_main
from common.errors import ConfigError, ModelError
from common.log import get_logger
from services.evaluate.config import LocalisationEvalConfig, System1EvalConfig

log = get_logger("evaluate")

DESCRIPTION = """\
The paper's evaluation protocol.

  hyloc evaluate system1 --data DIR [--split SPLIT] --model MODEL -o OUTDIR [--stride N]

`system1` scores System 1 alone on every test session of the split: the model predicts a pose from the BEV of
each scan (the same renderer and crop as in training), and OUTDIR gets Table I (per session and overall:
median and mean translation and rotation error, share within 5 m, frames) and Fig. 4 (share of predictions and
mean / median error per bin of the predicted uncertainty ‖σ²x, σ²y, σ²z‖₂) as table1.json (DESIGN §8) and
table1.md, an error CDF per session (system1_error_cdf.png) and the error against the predicted uncertainty
(system1_uncertainty.png). A model of another world (dataset root or training dates) is refused.

  hyloc evaluate localisation --data DIR [--split SPLIT] --map MAP --model MODEL --methods gp,fixed,uniform,sc
                              --attempts N -o OUTDIR [--workers W] [--seed S] [--max-updates 140] [--kidnaps N]

`localisation` is the paper's Table II: attempts start at frames drawn uniformly over the test sessions (the
BEV window before the start is available), the same for every method; each runs up to --max-updates updates of
BEV + seed + NDT-MCL and succeeds when the estimate comes within 0.75 m (held: it stays there 10 more updates).
Methods: gp (System 1's seeds), fixed (their mean with the fixed covariance), uniform (the paper's baseline,
optionally on the first --uniform-attempts), sc (fixed mode seeded by Scan Context, bench/scancontext.py),
gp_multi and fixed_multi (gp and fixed with System 1's multimodal seeds: up to K places from the model's place
bank, `hyloc gp bank`; the filter draws its seeds across them by weight). --method-attempts sc=300 runs a
costly method on the first 300 attempts only; table2 then also compares every method on those same attempts.
Times are CPU seconds on one thread per worker; results do not depend on --workers. OUTDIR gets table2.json
(DESIGN §8), table2.md (the paper's rows beside), attempts.jsonl and PNGs (time per session, time CDF with
failures censored). --kidnaps N adds N attempts that jump within the session after --kidnap-after updates.
Every finished attempt is appended to OUTDIR/attempts.partial.jsonl at once: after an interruption, the same
command with --resume runs only the rest (a journal of another config, map or model is refused).
A map or model of another world is refused.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc evaluate", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    s = sub.add_parser("system1", help="System 1 alone: Table I and Fig. 4", description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--data", metavar="DIR", help="NCLT root (real or simulated)")
    s.add_argument("--split", metavar="SPLIT", help="split file (default: the shipped paper split)")
    s.add_argument("--model", metavar="MODEL", help="trained model (hyloc gp train)")
    s.add_argument("-o", "--out", metavar="OUTDIR", help="output folder")
    s.add_argument("--stride", type=int, metavar="N", help="every N-th scan of each test session (default 1)")
    s.add_argument("--cache", metavar="DIR", help="BEV frame cache (default: bev_cache/ beside the model)")
    s.add_argument("--batch", type=int, metavar="B", help="frames per forward pass (default 64)")
    s.add_argument("--threads", type=int, metavar="T", help="torch CPU threads (default 1)")
    s.add_argument("--turned-choice", action="store_true", default=None,
                   help="System 1 as `gp serve --turned-choice` serves it (the BEV turned 180° too)")
    s.add_argument("--no-progress", action="store_false", dest="progress", default=None, help="no progress")
    add_common_arguments(s)
    loc = sub.add_parser("localisation", help="System 1 + System 2: Table II", description=DESCRIPTION,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    loc.add_argument("--data", metavar="DIR", help="NCLT root (real or simulated)")
    loc.add_argument("--split", metavar="SPLIT", help="split file (default: the shipped paper split)")
    loc.add_argument("--map", metavar="MAP", help="NDT map of the same world (hyloc map build)")
    loc.add_argument("--model", metavar="MODEL", help="trained System 1 model (needed by gp and fixed)")
    loc.add_argument("--methods", type=_methods, metavar="M,M", help="comma-separated of gp, fixed, uniform, sc, "
                     "gp_multi, fixed_multi (default gp,fixed,uniform)")
    loc.add_argument("--attempts", type=int, metavar="N", help="attempts, the same for every method (default 100)")
    loc.add_argument("--uniform-attempts", type=int, metavar="N", help="uniform on the first N attempts only")
    loc.add_argument("--method-attempts", type=_method_attempts, metavar="M=N,M=N",
                     help="these methods on their first N attempts only, e.g. sc=300,gp_multi=300 (table2 then "
                          "also compares every method on the same first N)")
    loc.add_argument("-o", "--out", metavar="OUTDIR", help="output folder")
    loc.add_argument("--workers", type=int, metavar="W", help="worker processes (default 1)")
    loc.add_argument("--seed", type=int, metavar="S", help="base seed (default 0)")
    loc.add_argument("--filter-seed", type=int, metavar="S",
                     help="the filters' particle draws from S instead of the base seed: the same attempts drawn "
                          "again, to see how much the figures (false `localised` most) owe to the draw")
    loc.add_argument("--max-updates", type=int, metavar="U", help="updates per attempt (default 140)")
    loc.add_argument("--kidnaps", type=int, metavar="N", help="extra attempts with a kidnap (default 0)")
    loc.add_argument("--kidnap-after", type=int, metavar="U", help="updates before the kidnap's jump (default 70)")
    loc.add_argument("--turned-choice", action="store_true", default=None,
                     help="System 1's seeds as `gp serve --turned-choice` serves them (the BEV turned 180° too)")
    loc.add_argument("--budget-minutes", type=float, metavar="MIN",
                     help="start no attempt after MIN minutes: the tables cover the finished runs (marked partial, "
                          "every method the same share) and --resume runs the rest")
    loc.add_argument("--resume", action="store_true", default=None,
                     help="continue an interrupted run from OUTDIR/attempts.partial.jsonl (same config, map, model)")
    loc.add_argument("--no-progress", action="store_false", dest="progress", default=None, help="no progress")
    add_common_arguments(loc)
    return p


def _methods(text: str) -> list[str]:
    return [m.strip() for m in text.split(",") if m.strip()]


def _method_attempts(text: str) -> dict[str, int]:
    """'sc=300,gp_multi=300' -> {"sc": 300, "gp_multi": 300} (the method names are checked by the config)."""
    out: dict[str, int] = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        name, eq, n = item.partition("=")
        if not eq or not n.strip().isdigit():
            raise argparse.ArgumentTypeError(f"{item!r}: expected METHOD=N with N a whole number, e.g. sc=300")
        out[name.strip()] = int(n)
    return out


def evaluate_system1(cfg: System1EvalConfig) -> dict[str, Any]:
    """Table I / Fig. 4 of a model on the split's test sessions; writes cfg.out and returns table1.json."""
    import torch
    from threadpoolctl import threadpool_limits

    from common.splits import load_split, world_id
    from services.bev.config import BevConfig
    from services.evaluate.plots import error_cdf_png, error_vs_uncertainty_png
    from services.evaluate.system1 import (
        PAPER_TABLE1_OVERALL,
        frame_errors,
        recall_figures,
        recall_markdown,
        table1,
        table1_markdown,
    )
    from services.gp.dataset import build_frames
    from services.gp.multimodal import frame_components, load_model_and_bank
    from services.gp.train import predict_frames

    assert cfg.data and cfg.model and cfg.out
    torch.set_num_threads(cfg.threads)
    threadpool_limits(cfg.threads, user_api="blas")  # numpy's too (the map places' matmuls)
    split = load_split(cfg.split)
    world = world_id(cfg.data, split)
    net, meta, bank = load_model_and_bank(cfg.model)
    if meta.get("world_id") != world:
        raise ModelError(f"{cfg.model}: model of world {meta.get('world_id')!r}, but {cfg.data} with this split is "
                         f"world {world!r} (trained on another dataset or split)")
    try:
        bev = BevConfig.model_validate(meta["bev_config"])
        crop_px = int(meta["config"]["crop_px"])
    except (KeyError, TypeError, ValueError) as e:
        raise ModelError(f"{cfg.model}: metadata lacks the BEV config or crop size the model was trained with: "
                         f"{e}") from e
    cache = Path(cfg.cache) if cfg.cache else Path(cfg.model).parent / "bev_cache"
    t0 = time.perf_counter()
    frames = build_frames(cfg.data, split.test, bev, world, cfg.stride, cache, progress=cfg.progress)
    t_frames = time.perf_counter() - t0
    t0 = time.perf_counter()
    pred = predict_frames(net, frames, np.arange(len(frames)), crop_px, batch=cfg.batch,
                          turned_choice=cfg.turned_choice)
    t_pred = time.perf_counter() - t0
    sessions = np.array([frames.dates[i] for i in frames.session])
    pos, quat = pred.position.double().numpy(), pred.quaternion.double().numpy()
    var = None if pred.variance is None else pred.variance.double().numpy()
    latent = None if pred.latent_variance is None else pred.latent_variance.double().numpy()
    doc = table1(pos, quat, frames.T_map_base, sessions.tolist(), var, latent)
    doc["config"] = {"evaluate": cfg.model_dump(mode="json"), "world_id": world, "model_stage": int(meta["stage"]),
                     "model_epoch": meta.get("epoch"), "bev_config": meta["bev_config"], "crop_px": crop_px,
                     "seconds": {"bev_frames": round(t_frames, 2), "prediction": round(t_pred, 2)},
                     "prediction_ms_per_frame": 1e3 * t_pred / max(len(frames), 1)}
    if pred.turned is not None:  # --turned-choice: how often the turned view was the GP's more certain answer
        doc["turned_choice"] = {"frames_turned": int(pred.turned.sum()),
                                "share_turned": float(pred.turned.float().mean())}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    md = table1_markdown(doc, paper=PAPER_TABLE1_OVERALL)
    if bank is not None:  # the multimodal System 1 (issue 12): recall@1 and recall@K on the same frames
        t0 = time.perf_counter()
        comps = frame_components(net, frames.images, crop_px, bank, cfg.components, bev.resolution_m, cfg.batch)
        doc["multimodal"] = recall_figures(comps, frames.T_map_base, sessions.tolist(), cfg.components.components)
        doc["config"]["seconds"]["multimodal"] = round(time.perf_counter() - t0, 2)
        gp_within = {**{d: s["within_5m"] for d, s in doc["sessions"].items()}, "overall": doc["overall"]["within_5m"]}
        md += recall_markdown(doc["multimodal"], gp_within)
    (out / "table1.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "table1.md").write_text(md)
    trans, _ = frame_errors(pos, quat, frames.T_map_base)
    error_cdf_png(trans, sessions, out / "system1_error_cdf.png", f"System 1 on {Path(cfg.data).name}: error CDF")
    if var is not None:
        error_vs_uncertainty_png(trans, var, out / "system1_uncertainty.png",
                                 "System 1: error against predicted uncertainty")
    return doc


def _localisation(args: argparse.Namespace) -> int:
    from services.evaluate.localisation import METHOD_LABEL, evaluate_localisation

    overrides = {k: getattr(args, k) for k in ("data", "split", "map", "model", "methods", "attempts",
                                                "uniform_attempts", "method_attempts", "out", "workers", "seed",
                                                "filter_seed", "max_updates", "kidnaps", "kidnap_after", "progress",
                                                "resume", "budget_minutes", "turned_choice")}
    cfg = resolve_config(LocalisationEvalConfig, args, overrides)
    if maybe_dump(cfg, args):
        return 0
    if not (cfg.data and cfg.map and cfg.out):
        raise ConfigError("hyloc evaluate localisation: --data DIR, --map MAP and -o OUTDIR are required")
    doc = evaluate_localisation(cfg)
    for m, f in doc["methods"].items():
        med = "-" if f["median_time_s"] is None else f"{f['median_time_s']:.3f}"
        print(f"evaluate localisation: {METHOD_LABEL.get(m, m)}: {f['attempts']} attempts, success "
              f"{100 * (f['success_rate'] or 0):.1f} %, held {100 * (f['held_success_rate'] or 0):.1f} %, median "
              f"{med} s, false localised {100 * (f['false_localised_rate'] or 0):.1f} %")
    print(f"evaluate localisation: -> {Path(cfg.out) / 'table2.json'}")
    return 0


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.what == "localisation":
        return _localisation(args)
    overrides = {k: getattr(args, k) for k in ("data", "split", "model", "out", "stride", "cache", "batch",
                                                "threads", "progress", "turned_choice")}
    cfg = resolve_config(System1EvalConfig, args, overrides)
    if maybe_dump(cfg, args):
        return 0
    if not (cfg.data and cfg.model and cfg.out):
        raise ConfigError("hyloc evaluate system1: --data DIR, --model MODEL and -o OUTDIR are required")
    doc = evaluate_system1(cfg)
    o = doc["overall"]
    print(f"evaluate system1: {o['frames']} frames: median {o['median_trans_m']:.2f} m / {o['median_rot_deg']:.2f} "
          f"deg, mean {o['mean_trans_m']:.2f} m / {o['mean_rot_deg']:.2f} deg, within 5 m "
          f"{100 * o['within_5m']:.1f} %  -> {Path(cfg.out) / 'table1.json'}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
