"""`hyloc gp train ...`: train System 1 (also under `torchrun --nproc-per-node N -m services.gp train ...`);
`hyloc gp serve --model MODEL [--map MAP] [--multimodal]`: System 1 on the bus (bev in, gp/seed out);
`hyloc gp bank --model MODEL --data DIR`: add the place bank multimodal seeds retrieve from;
`hyloc gp places --model MODEL --map MAP`: add the places rendered from the NDT map that no training drove."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from common.config import deep_update, dump_config, read_config_file, validation_fields
from common.errors import ConfigError
from common.log import get_logger
from services.gp.config import GpTrainConfig, preset

if TYPE_CHECKING:
    from services.gp.multimodal import PolarConfig

log = get_logger("gp")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc gp", description="System 1: the deep-kernel GP pose predictor.")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train on the training sessions of an NCLT root",
                       description="Render BEVs of the split's training sessions (cached), train stage 1 (network, "
                                   "pose + geometric-consistency losses) and stage 2 (SVGP by the ELBO, backbone "
                                   "frozen), checkpointing every epoch to MODEL. Under torchrun it trains with "
                                   "DistributedDataParallel (gloo on CPU, NCCL on CUDA); rank 0 writes.")
    t.add_argument("--data", help="NCLT root (real or simulated) or a folder of ROS bags (README: your own robot)")
    t.add_argument("--split", help="split file (default: the shipped paper split)")
    t.add_argument("-o", "--out", help="model file to write (and to resume from)")
    t.add_argument("--preset", choices=["small", "paper"], default="small", help="network and optimiser preset")
    t.add_argument("--device", choices=["cpu", "cuda"], help="training device (default cpu)")
    t.add_argument("--resume", action="store_true", help="continue the run checkpointed in MODEL")
    t.add_argument("--cache", metavar="DIR", help="BEV frame cache (default: bev_cache/ beside MODEL)")
    t.add_argument("--init-from", metavar="CKPT",
                   help="start the network (backbone, context, MLP, branches) at another checkpoint's weights: "
                        "fine-tune a model of this world under other settings, or start from a backbone trained "
                        "on other worlds; the GP head, the normalisation and the schedule start fresh")
    t.add_argument("--epochs1", type=int, metavar="N", help="stage-1 epochs (overrides the preset)")
    t.add_argument("--epochs2", type=int, metavar="N", help="stage-2 epochs (overrides the preset)")
    t.add_argument("--seed", type=int, help="seed of initial weights, data order and augmentation")
    t.add_argument("--threads", type=int, help="torch CPU threads per process")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common_arguments(t)
    s = sub.add_parser("serve", help="serve System 1 on the bus: bev in, gp/seed out",
                       description="Subscribes bev; for every BevImage publishes one PoseSeed on gp/seed "
                                   "(source_stamp_ns = the BEV's, position_cov = diag of the GP's per-axis "
                                   "variances, orientation_cov = the configured roll/pitch/yaw variances, "
                                   "latency_ms = compute time; a multimodal seed, the default with a verified "
                                   "place bank, also carries its up to K weighted places, the top-level fields "
                                   "being the heaviest's). A BEV of another geometry than the model's is "
                                   "refused and counted. Refuses at start a corrupt model, a stage-1 model, or "
                                   "one of another world than --map's.")
    s.add_argument("--model", help="GP model checkpoint (hyloc gp train -o MODEL)")
    s.add_argument("--map", help="NDT map whose world the model must be of (hyloc map build -o MAP)")
    s.add_argument("--threads", type=int, metavar="N", help="torch CPU threads (default 1)")
    s.add_argument("--queue", type=int, metavar="N", help="BEV images queued while predicting (default 64)")
    s.add_argument("--multimodal", action="store_true", default=None,
                   help="multimodal seeds (PoseSeed version 2): the GP's prediction and up to K-1 more places "
                        "retrieved from the model's place bank, weighted (needs a bank: hyloc gp bank). The default "
                        "where the bank holds polar descriptors (verified places; `hyloc gp bank` stores them)")
    s.add_argument("--unimodal", action="store_false", dest="multimodal", default=None,
                   help="seeds of the GP's prediction alone (PoseSeed version 1), whatever the model holds")
    s.add_argument("--turned-choice", action="store_true", default=None,
                   help="also predict on the BEV turned 180° and serve the prediction the GP is more certain of, "
                        "its heading turned back: streets driven the other way round (twice the network's work)")
    add_bus_arguments(s)
    add_common_arguments(s)
    b = sub.add_parser("bank", help="add a place bank to a trained model (for multimodal seeds)",
                       description="Compute the GP features of the training frames of the model's own split (one "
                                   "per --stride-m of travel or --yaw-stride-deg of turning) and store them with "
                                   "their poses and the polar descriptors of their BEVs (for verifying candidates) in "
                                   "the model file (state.place_bank, covered by its SHA-256), so "
                                   "`hyloc gp serve --multimodal` can say 'one of these places'. `hyloc gp train` "
                                   "adds one itself at the end; this is for models trained before.")
    b.add_argument("--model", help="trained stage-2 model (rewritten in place unless -o)")
    b.add_argument("--data", help="the NCLT root the model was trained on")
    b.add_argument("-o", "--out", help="write the model with its bank here instead")
    b.add_argument("--cache", metavar="DIR", help="BEV frame cache (default: bev_cache/ beside MODEL)")
    b.add_argument("--stride-m", type=float, help="one bank frame per this much travel (default 1 m)")
    b.add_argument("--yaw-stride-deg", type=float, help="... or this much turning (default 15°)")
    b.add_argument("--no-progress", action="store_false", dest="progress", default=None, help="no progress bar")
    add_common_arguments(b)
    pl = sub.add_parser("places", help="add places rendered from the NDT map to a model (streets no training drove)",
                        description="Find the map's open ground a robot could reach (room for it over the "
                                    "ground, connected to the streets the training drove; ground the map never saw "
                                    "included), one place per --spacing-m, at least --min-bank-m from every bank "
                                    "frame, render the BEV of the map's cells at each (means and tops, on flat "
                                    "ground out to --ground-fill-m, through the live renderer) and store "
                                    "their positions and polar descriptors in the model file (state.map_places, "
                                    "covered by its SHA-256). Verified multimodal seeds then match every place too "
                                    "wherever the bank's own best match is poor (map_places_above in the components "
                                    "config), so System 1 can propose a street that only the map saw. Run it again "
                                    "after `hyloc gp bank` (the places keep away from the bank they were built "
                                    "beside).")
    pl.add_argument("--model", help="trained model with a verified place bank (rewritten in place unless -o)")
    pl.add_argument("--map", help="the NDT map of the model's world (hyloc map build -o MAP)")
    pl.add_argument("-o", "--out", help="write the model with its places here instead")
    pl.add_argument("--spacing-m", type=float, help="one place per this many metres each way (default 3)")
    pl.add_argument("--min-bank-m", type=float, help="no place nearer than this to a bank frame (default 4 m)")
    pl.add_argument("--ground-fill-m", type=float, help="render flat ground out to this range under each place "
                    "(default 25 m; 0: the map's cells alone)")
    pl.add_argument("--no-progress", action="store_false", dest="progress", default=None, help="no progress bar")
    add_common_arguments(pl)
    return p


def resolve_train_config(args: argparse.Namespace) -> GpTrainConfig:
    """Preset <- --config FILE <- flags."""
    data = preset(args.preset).model_dump(mode="json")
    if args.config:
        data = deep_update(data, read_config_file(args.config))
    flags: dict[str, Any] = {"device": args.device, "seed": args.seed, "threads": args.threads}
    data.update({k: v for k, v in flags.items() if v is not None})
    for stage, epochs in (("stage1", args.epochs1), ("stage2", args.epochs2)):
        if epochs is not None and isinstance(data.get(stage), dict):  # a file's non-object is refused below
            data[stage] = {**data[stage], "epochs": epochs}
    try:
        return GpTrainConfig.model_validate(data)
    except ValidationError as e:  # one line naming the file and each key, as common.config.build_config does
        raise ConfigError(f"{args.config or 'command line'}: invalid GpTrainConfig: {validation_fields(e)}") from e


def _train(args: argparse.Namespace) -> int:
    cfg = resolve_train_config(args)
    if args.dump_config:
        print(dump_config(cfg))
        return 0
    if not args.data or not args.out:
        raise ConfigError("hyloc gp train: --data DIR and -o MODEL are required")
    import torch

    from common.splits import load_split, world_id
    from services.bev.config import BevConfig
    from services.gp.dataset import build_frames
    from services.gp.train import init_distributed, train

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    di = init_distributed(cfg.device)
    split = load_split(args.split)
    world = world_id(args.data, split)
    bev = BevConfig.from_preset(cfg.bev_preset, k=cfg.bev_scans)
    if (bev.pixels - cfg.crop_px) % 2 or cfg.crop_px > bev.pixels:
        raise ConfigError(f"crop_px {cfg.crop_px} does not fit centred in the {bev.pixels} px BEV of preset "
                          f"{cfg.bev_preset!r} (expected crop <= {bev.pixels}, difference even)")
    out = Path(args.out)
    cache = Path(args.cache) if args.cache else out.parent / "bev_cache"
    # every rank builds (or loads) the frames; rank 0 first so the others read its cache
    if di.rank != 0:
        torch.distributed.barrier()
    frames = build_frames(args.data, split.train, bev, world, cfg.frame_stride, cache,
                          progress=di.rank == 0 and not args.no_progress)
    if di.rank == 0 and di.distributed:
        torch.distributed.barrier()
    if di.rank == 0:  # only rank 0 logs
        log.info("%d training frames of %d sessions, world %s", len(frames), len(split.train), world)
    meta = {"world_id": world, "split": split.to_json(), "bev_config": json.loads(bev.model_dump_json()),
            "frames": len(frames)}
    net = train(frames, cfg, out, meta, resume=args.resume, progress=not args.no_progress, di=di,
                init_from=args.init_from)
    if di.rank == 0 and net.stage == 2:
        _add_bank(out, net, frames, cfg.crop_px, bev.resolution_m, BANK_STRIDE_M, BANK_YAW_STRIDE_DEG)
    if di.rank == 0:
        print(f"gp: model {out} (stage {net.stage}), world {world}")
    if di.distributed:
        torch.distributed.destroy_process_group()
    return 0


#: the place bank `hyloc gp train` adds: one training frame per metre of travel or 15° of turning
BANK_STRIDE_M, BANK_YAW_STRIDE_DEG = 1.0, 15.0


def _add_bank(model: Path, net: Any, frames: Any, crop_px: int, resolution_m: float, stride_m: float,
              yaw_stride_deg: float, out: Path | None = None, polar: PolarConfig | None = None) -> None:
    from services.gp.multimodal import DEFAULT_POLAR, add_place_bank, build_place_bank

    bank = build_place_bank(net, frames, crop_px, resolution_m, stride_m, yaw_stride_deg,
                            polar=DEFAULT_POLAR if polar is None else polar)
    add_place_bank(model, bank, {"stride_m": stride_m, "yaw_stride_deg": yaw_stride_deg}, out)
    log.info("place bank: %d of %d training frames -> %s", len(bank), len(frames), out or model)


def _bank(args: argparse.Namespace) -> int:
    import torch

    from common.errors import ModelError
    from common.splits import parse_split, world_id
    from services.bev.config import BevConfig
    from services.gp.dataset import build_frames
    from services.gp.multimodal import GpBankConfig
    from services.gp.train import load_model

    cfg = resolve_config(GpBankConfig, args, {k: getattr(args, k) for k in ("model", "data", "out", "cache",
                                                                            "stride_m", "yaw_stride_deg",
                                                                            "progress")})
    if maybe_dump(cfg, args):
        return 0
    if not cfg.model or not cfg.data:
        raise ConfigError("hyloc gp bank: --model MODEL and --data DIR are required")
    torch.set_num_threads(1)
    net, meta = load_model(cfg.model)
    if net.stage != 2:
        raise ModelError(f"{cfg.model}: a place bank needs a stage-2 model (its GP features), found stage {net.stage}")
    split = parse_split(meta.get("split"), f"{cfg.model}: meta.split")
    world = world_id(cfg.data, split)
    if world != meta.get("world_id"):
        raise ModelError(f"{cfg.model}: model of world {meta.get('world_id')!r}, but {cfg.data} with its split is "
                         f"world {world!r}: give the NCLT root it was trained on")
    bev = BevConfig.model_validate(meta["bev_config"])
    cache = Path(cfg.cache) if cfg.cache else Path(cfg.model).parent / "bev_cache"
    frames = build_frames(cfg.data, split.train, bev, world, int(meta["config"]["frame_stride"]), cache,
                          progress=cfg.progress)
    _add_bank(Path(cfg.model), net, frames, int(meta["config"]["crop_px"]), bev.resolution_m, cfg.stride_m,
              cfg.yaw_stride_deg, Path(cfg.out) if cfg.out else None, cfg.polar)
    print(f"gp bank: {cfg.out or cfg.model}: place bank of world {world}")
    return 0


def _places(args: argparse.Namespace) -> int:
    import time

    from common.errors import ModelError
    from common.ndt_map import NdtMap
    from services.bev.config import BevConfig
    from services.gp.map_places import GpPlacesConfig, add_map_places, build_map_places
    from services.gp.multimodal import load_model_and_bank

    cfg = resolve_config(GpPlacesConfig, args, {k: getattr(args, k) for k in ("model", "map", "out", "spacing_m",
                                                                             "min_bank_m", "ground_fill_m",
                                                                             "progress")})
    if maybe_dump(cfg, args):
        return 0
    if not cfg.model or not cfg.map:
        raise ConfigError("hyloc gp places: --model MODEL and --map MAP are required")
    _, meta, bank = load_model_and_bank(cfg.model)
    if bank is None or bank.polar is None:
        raise ModelError(f"{cfg.model}: map places are matched against polar descriptors, and the model has no place "
                         f"bank holding them (add one: hyloc gp bank --model {cfg.model} --data DIR)")
    ndt_map = NdtMap.load(cfg.map, expected_world_id=meta.get("world_id"))
    bev = BevConfig.model_validate(meta["bev_config"])
    grid = bank.polar_grid(bev.pixels, bev.resolution_m)
    assert grid is not None  # the bank holds descriptors
    t0 = time.perf_counter()
    places, h = build_map_places(ndt_map, bank.positions, bev, grid, cfg.spacing_m, cfg.min_bank_m, cfg.progress,
                                 cfg.ground_fill_m)
    about = {"map": str(cfg.map), "map_world_id": ndt_map.world_id, "spacing_m": cfg.spacing_m,
             "min_bank_m": cfg.min_bank_m, "ground_fill_m": cfg.ground_fill_m, "base_height_m": round(h, 3)}
    add_map_places(cfg.model, places, about, cfg.out or None)
    n = 0 if places is None else len(places)
    log.info("map places: %d (%g m apart, >= %g m from the bank's %d frames, base %.2f m over the ground) in "
             "%.0f s -> %s", n, cfg.spacing_m, cfg.min_bank_m, len(bank), h, time.perf_counter() - t0,
             cfg.out or cfg.model)
    if places is None:
        log.warning("%s: no open ground at least %g m from the bank's frames: the model holds no map places",
                    cfg.map, cfg.min_bank_m)
    print(f"gp places: {cfg.out or cfg.model}: {n} map places of world {ndt_map.world_id}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from services.gp.serve import GpServeConfig  # torch only for the command that needs it

    cfg = resolve_config(GpServeConfig, args, {"model": args.model, "map": args.map, "threads": args.threads,
                                               "queue": args.queue, "multimodal": args.multimodal,
                                               "turned_choice": args.turned_choice})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    if not cfg.model:
        raise ConfigError("hyloc gp serve: --model MODEL is required (train one with `hyloc gp train`)")
    from services.gp.node import run_gp_serve

    return run_gp_serve(cfg, bus_cfg)


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "train":
        return _train(args)
    if args.cmd == "serve":
        return _serve(args)
    if args.cmd == "bank":
        return _bank(args)
    if args.cmd == "places":
        return _places(args)
    raise ConfigError(f"hyloc gp: unknown subcommand {args.cmd!r}")


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
