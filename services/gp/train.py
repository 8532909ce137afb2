"""Training of System 1 in two stages (DESIGN §7 gp), on one process or many (torchrun + DDP).

Stage 1 trains the network with the pose and geometric-consistency losses; stage 2 freezes the
backbone and trains the SVGP by the ELBO with the FC layers and context stack at reduced rates.
A checkpoint is written after every epoch (rank 0 only); `resume=True` continues from it to the same
parameters as an uninterrupted run: the data order (DistributedSampler, seeded by cfg.seed and the
epoch), the augmentation (a pure function of seed, stage, epoch, index), the optimiser state and
the learning rate (a function of the epoch) all restart where they were.

Distributed: `cfg.batch_size` (or the stage's own batch_size) is the GLOBAL batch; each of the W
processes takes batch_size / W pairs and DistributedDataParallel averages the gradients (losses are
per-frame means, so the average over equal shards is the full-batch gradient). GroupNorm, not BatchNorm, keeps a step
independent of the split.
"""

from __future__ import annotations

import gc
import hashlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import ValidationError
from torch import distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

from common.config import validation_fields
from common.errors import ConfigError, ModelError
from common.gp_checkpoint import load_checkpoint, save_checkpoint
from common.log import get_logger
from services.gp.config import GpTrainConfig, ModelConfig
from services.gp.dataset import FrameSet, PairDataset, centre_crop, split_train_val
from services.gp.losses import lr_at, stage1_loss, stage2_feature_loss, stage2_loss, stage_param_groups
from services.gp.model import PoseNet, Prediction
from services.gp.turned import choose_turned, split_batch, turn_images

log = get_logger("gp.train")
KIND = "hyloc-gp-model"


@dataclass
class DistInfo:
    """This process's place in a run: rank, world size, torch device."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def distributed(self) -> bool:
        return self.world > 1


def init_distributed(device: str) -> DistInfo:
    """From torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK): gloo on CPU, NCCL on CUDA."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available (expected a GPU, found none)")
    if world <= 1:
        return DistInfo(0, 1, torch.device("cuda" if device == "cuda" else "cpu"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda":
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    dev = torch.device("cuda", local) if device == "cuda" else torch.device("cpu")
    return DistInfo(dist.get_rank(), dist.get_world_size(), dev)


def numpy_rng_state() -> dict[str, Any]:
    """numpy's global RNG state as tensors and numbers (training draws nothing from it: augmentation uses a
    Generator seeded per (seed, stage, epoch, index); saved so a resumed process starts exactly where it was)."""
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    return {"name": str(name), "keys": torch.from_numpy(np.asarray(keys, np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def set_numpy_rng_state(s: dict[str, Any]) -> None:
    np.random.set_state((s["name"], s["keys"].numpy().astype(np.uint32), s["pos"], s["has_gauss"],
                         s["cached_gaussian"]))


def position_norm(T_map_base: NDArray[np.float64], min_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-axis mean and std (floored at min_std) of training positions, metres (3,) each."""
    p = T_map_base[:, :3, 3]
    return torch.from_numpy(p.mean(0)).float(), torch.from_numpy(np.maximum(p.std(0), min_std)).float()


def build_model(cfg: ModelConfig, pos_mean: torch.Tensor, pos_std: torch.Tensor, seed: int) -> PoseNet:
    """A fresh model; the seed fixes its initial weights (the same on every DDP process)."""
    torch.manual_seed(seed)
    return PoseNet(cfg, pos_mean, pos_std)


#: the network's parts `init_from` copies: everything but the GP head, its likelihood and the position
#: normalisation, which belong to the training frames of this run
NETWORK_PARTS = ("backbone.", "context.", "mlp.", "pos_branch.", "pos_head.", "quat_branch.")


def file_sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def init_network_from(net: PoseNet, path: str | os.PathLike[str]) -> dict[str, Any]:
    """Start `net`'s network (NETWORK_PARTS) at the weights of the checkpoint at `path` (a model of this run's
    world to fine-tune, or a backbone trained on other worlds); the GP head and the normalisation stay this run's
    (stage 2 starts the GP at this run's features anyway). ModelError naming the file and the tensor when the
    architectures differ. Returns what the run's meta records of the source: path, SHA-256, world, stage, epoch."""
    meta, state = load_checkpoint(path)
    src = model_from_checkpoint(path, meta, state).state_dict()
    own = net.state_dict()
    names = [k for k in own if k.startswith(NETWORK_PARTS)]
    for k in names:
        if k not in src:
            raise ModelError(f"{path}: --init-from: expected network tensor {k!r} (the model's architecture), "
                             "found none: the checkpoint's ModelConfig differs")
        if src[k].shape != own[k].shape:
            raise ModelError(f"{path}: --init-from: tensor {k!r} expected shape {tuple(own[k].shape)}, found "
                             f"{tuple(src[k].shape)}: the checkpoint's ModelConfig differs")
    with torch.no_grad():
        for k in names:
            own[k].copy_(src[k])
    return {"path": str(Path(path).resolve()), "file_sha256": file_sha256(path), "world_id": meta.get("world_id"),
            "stage": meta.get("stage"), "epoch": meta.get("epoch"), "tensors": len(names)}


def make_optimizer(net: PoseNet, stage: int, cfg: GpTrainConfig) -> torch.optim.Adam:
    return torch.optim.Adam(stage_param_groups(net, stage, cfg))


def set_lr(opt: torch.optim.Optimizer, cfg: GpTrainConfig, stage: int, epoch: int) -> None:
    base = lr_at(cfg, stage, epoch)
    for g in opt.param_groups:
        g["lr"] = base * g.get("lr_scale", 1.0)


def wrap(net: PoseNet, di: DistInfo) -> Any:
    """The module the loss calls: the net itself, or its DDP wrapper over the parameters of this stage."""
    if not di.distributed:
        return net
    ids = [di.device.index] if di.device.type == "cuda" else None
    # buffers (the position normalisation) are equal on every rank by construction: nothing to sync
    return DistributedDataParallel(net, device_ids=ids)


def train_step(model: Any, net: PoseNet, opt: torch.optim.Optimizer, batch: tuple[torch.Tensor, ...], stage: int,
               cfg: GpTrainConfig, num_data: int, device: torch.device) -> dict[str, float]:
    """One optimiser step on a batch of pairs (img_a, p_a, q_a, img_b, p_b, q_b)."""
    ia, pa, qa, ib, pb, qb = (t.to(device) for t in batch)
    opt.zero_grad(set_to_none=True)
    if stage == 1:
        loss, stats = stage1_loss(model, (ia, ib), (pa, pb), (qa, qb), cfg, net)
    else:
        loss, stats = stage2_loss(model, (ia, ib), (pa, pb), (qa, qb), cfg, net, num_data)
    loss.backward()
    clip = (cfg.stage1 if stage == 1 else cfg.stage2).grad_clip
    if clip is not None:
        torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], clip)
    opt.step()
    return stats


def predict_frames(net: PoseNet, frames: FrameSet, idx: NDArray[np.int64], crop_px: int, batch: int = 64,
                   device: torch.device | None = None, turned_choice: bool = False) -> Prediction:
    """Centre-crop predictions for frames[idx]: position (N, 3) m, variance (N, 3) or None, quat (N, 4).
    turned_choice: each frame's BEV turned 180° is predicted too and the GP's more certain answer kept
    (services.gp.turned; `turned` says which; a stage-2 model)."""
    dev = device or torch.device("cpu")
    outs: list[Prediction] = []
    for a in range(0, len(idx), batch):
        crops = centre_crop(frames.images[idx[a:a + batch]], crop_px)
        if turned_choice:
            both = net.predict(torch.from_numpy(np.concatenate([crops, turn_images(crops)]))[:, None].to(dev))
            outs.append(choose_turned(*split_batch(both, len(crops)))[0])
            continue
        imgs = torch.from_numpy(np.ascontiguousarray(crops))
        outs.append(net.predict(imgs[:, None].to(dev)))
    if not outs:
        return Prediction(torch.zeros(0, 3), None, torch.zeros(0, 4))

    def cat(name: str) -> torch.Tensor | None:
        parts = [getattr(o, name) for o in outs]
        return None if parts[0] is None else torch.cat(parts).cpu()

    return Prediction(torch.cat([o.position for o in outs]).cpu(), cat("variance"),
                      torch.cat([o.quaternion for o in outs]).cpu(), cat("latent_variance"), turned=cat("turned"))


def pose_errors(pred: Prediction, T_map_base: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """3D position error (m) and rotation angle error (deg) per frame."""
    p = T_map_base[:, :3, 3]
    et = np.linalg.norm(pred.position.double().numpy() - p, axis=1)
    from common.geometry import quat_to_matrix, rotation_angle
    R_hat = quat_to_matrix(pred.quaternion.double().numpy())
    er = np.degrees(rotation_angle(R_hat.reshape(-1, 3, 3), T_map_base[:, :3, :3]))
    return et, np.asarray(er, np.float64).reshape(-1)


@torch.no_grad()
def frame_features(net: PoseNet, frames: FrameSet, idx: NDArray[np.int64], crop_px: int, device: torch.device,
                   batch: int = 64) -> torch.Tensor:
    """GP features (N, feature_dim) of the centre crops of frames[idx], eval mode."""
    was_training = net.training
    net.eval()
    feats = []
    for a in range(0, len(idx), batch):
        imgs = torch.from_numpy(np.ascontiguousarray(centre_crop(frames.images[idx[a:a + batch]], crop_px)))
        feats.append(net.features(imgs[:, None].to(device))[0])
    net.train(was_training)
    return torch.cat(feats) if feats else torch.zeros(0, net.cfg.feature_dim, device=device)


def network_frozen_in_stage2(cfg: GpTrainConfig) -> bool:
    """Both stage-2 lr scales 0: the network is a fixed function in stage 2, so its features are computed once."""
    return cfg.stage2_fc_lr_scale == 0 and cfg.stage2_context_lr_scale == 0


def feature_batches(n: int, batch: int, seed: int, epoch: int) -> list[torch.Tensor]:
    """A shuffled partition of range(n) into batches of `batch` rows, a pure function of (seed, epoch)."""
    g = torch.Generator().manual_seed(int(np.random.SeedSequence([seed, 2, epoch]).generate_state(1)[0]))
    return list(torch.randperm(n, generator=g).split(batch))


def feature_step(net: PoseNet, opt: torch.optim.Optimizer, feats: torch.Tensor, targets: torch.Tensor,
                 rows: torch.Tensor, cfg: GpTrainConfig) -> dict[str, float]:
    """One stage-2 step of the GP head alone on cached features (N, D) and normalised positions (N, 3)."""
    opt.zero_grad(set_to_none=True)
    loss, stats = stage2_feature_loss(net, feats[rows], targets[rows], len(feats))
    loss.backward()
    if cfg.stage2.grad_clip is not None:
        torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], cfg.stage2.grad_clip)
    opt.step()
    return stats


@torch.no_grad()
def init_inducing_points(net: PoseNet, frames: FrameSet, train_idx: NDArray[np.int64], crop_px: int,
                         device: torch.device, labels: bool = False, train_feats: torch.Tensor | None = None) -> None:
    """Stage 2 starts with the inducing points at features of training frames (candidates: up to 4 M evenly
    spaced ones; `PoseNet.init_gp` spreads M of them by farthest-point sampling); labels: their outputs start
    at the frames' true positions, else at the stage-1 head's predictions. train_feats: the features of every
    frame of train_idx when the caller has them already (stage 2 on cached features), so none is computed twice."""
    n = min(len(train_idx), 4 * net.cfg.inducing_points)
    rows = np.linspace(0, len(train_idx) - 1, n).round().astype(np.int64)
    pick = train_idx[rows]
    positions = torch.from_numpy(frames.T_map_base[pick, :3, 3]) if labels else None
    feats = train_feats[torch.from_numpy(rows)] if train_feats is not None else frame_features(
        net, frames, pick, crop_px, device)
    net.init_gp(feats, positions_m=positions)


def run_meta(cfg: GpTrainConfig, extra: dict[str, Any], net: PoseNet, stage: int, epoch: int, complete: bool,
             history: list[dict[str, Any]]) -> dict[str, Any]:
    pos_mean, pos_std = net.norm_stats()
    return {"kind": KIND, "config": cfg.model_dump(mode="json"), **extra, "stage": stage, "epoch": epoch,
            "complete": complete, "history": history,
            "normalisation": {"mean_m": pos_mean.tolist(), "std_m": pos_std.tolist()}}


def train(frames: FrameSet, cfg: GpTrainConfig, out: str | os.PathLike[str], extra_meta: dict[str, Any],
          resume: bool = False, progress: bool = True, di: DistInfo | None = None,
          stop_after_epochs: int | None = None, on_epoch: Callable[[dict[str, Any]], None] | None = None,
          init_from: str | os.PathLike[str] | None = None) -> PoseNet:
    """Train both stages on `frames`; checkpoint to `out` every epoch. Returns the trained net.

    extra_meta (world_id, split, bev_config, ...) is stored in every checkpoint. stop_after_epochs
    ends the run after that many epochs of this call (an interruption, for the resume test). init_from: a
    checkpoint whose network weights the run starts from (init_network_from; recorded as meta `init_from`);
    a resumed run must name the same one, and takes its weights from its own checkpoint.
    """
    di = di or DistInfo()
    out = Path(out)
    train_idx, val_idx = split_train_val(frames, cfg.val_every)
    if len(train_idx) < 2:
        raise ConfigError(f"{out}: training needs at least 2 training frames, found {len(train_idx)}")
    pos_mean, pos_std = position_norm(frames.T_map_base[train_idx], cfg.min_position_std_m)
    net = build_model(cfg.model, pos_mean, pos_std, cfg.seed).to(di.device)
    stage0, epoch0, history, opt_state = 1, 0, [], None
    if resume and out.is_file():
        meta, state = load_checkpoint(out)
        if meta.get("config") != cfg.model_dump(mode="json"):
            raise ConfigError(f"{out}: --resume with another config than the checkpoint's "
                              "(expected the same preset and values; see its meta config)")
        for k in ("world_id", "split"):
            if k in extra_meta and meta.get(k) != extra_meta[k]:
                raise ModelError(f"{out}: --resume: checkpoint {k} {meta.get(k)!r}, this run {extra_meta[k]!r}")
        recorded = (meta.get("init_from") or {}).get("path")
        if recorded != (None if init_from is None else str(Path(init_from).resolve())):
            raise ConfigError(f"{out}: --resume with --init-from {init_from}, the checkpoint's run started from "
                              f"{recorded} (expected the same)")
        extra_meta = {**extra_meta, **({"init_from": meta["init_from"]} if recorded else {})}
        net.load_state_dict(state["model"])
        stage0, epoch0, history = int(meta["stage"]), int(meta["epoch"]), list(meta["history"])
        opt_state = state.get("optimizer")
        torch.set_rng_state(state["torch_rng"])
        if "numpy_rng" in state:
            set_numpy_rng_state(state["numpy_rng"])
        log.info("resuming %s at stage %d after epoch %d", out, stage0, epoch0)
    elif init_from is not None:
        source = init_network_from(net, init_from)
        extra_meta = {**extra_meta, "init_from": source}
        log.info("network started from %s (%d tensors, world %s, stage %s epoch %s)", init_from, source["tensors"],
                 source["world_id"], source["stage"], source["epoch"])
    dataset = PairDataset(frames, train_idx, cfg.crop_px, cfg.max_pair_gap, math.radians(cfg.max_rotation_deg),
                          cfg.seed, cfg.reverse_probability)
    sampler: DistributedSampler[int] = DistributedSampler(dataset, num_replicas=di.world, rank=di.rank,
                                                          shuffle=True, seed=cfg.seed)
    t0 = time.perf_counter()
    done_this_call = 0
    minutes0 = history[-1]["minutes"] if history else 0.0
    for stage in (1, 2):
        scfg = cfg.stage1 if stage == 1 else cfg.stage2
        n_ep = scfg.epochs
        per_rank = max(1, (scfg.batch_size or cfg.batch_size) // di.world)
        loader = DataLoader(dataset, batch_size=per_rank, sampler=sampler, num_workers=0)
        start = epoch0 if stage == stage0 else (0 if stage > stage0 else n_ep)
        if start >= n_ep:
            continue
        cached = stage == 2 and network_frozen_in_stage2(cfg)
        if cached:
            # The network is fixed: the GP head trains on the centre-crop features of every training frame,
            # computed once. Every DDP process takes the same full batches (a few ms each), so the processes
            # stay equal without a gradient exchange and the result does not depend on their number.
            feats = frame_features(net, frames, train_idx, cfg.crop_px, di.device)
        if stage == 2 and start == 0:
            stage_param_groups(net, 2, cfg)
            init_inducing_points(net, frames, train_idx, cfg.crop_px, di.device, labels=cfg.gp_init == "labels",
                                 train_feats=feats if cached else None)
        opt = make_optimizer(net, stage, cfg)
        if opt_state is not None and stage == stage0 and start > 0:
            opt.load_state_dict(opt_state)
        if cached:
            targets = net.to_norm(torch.from_numpy(frames.T_map_base[train_idx, :3, 3]).float().to(di.device))
            rows_per_step = 2 * (scfg.batch_size or cfg.batch_size)  # a pair is two frames
            steps_per_epoch = math.ceil(len(feats) / rows_per_step)
        model = net if cached else wrap(net, di)
        bar = None
        if progress and di.rank == 0:
            from common.progress import progress_bar
            per_epoch = steps_per_epoch if cached else len(loader)
            bar = progress_bar(total=(n_ep - start) * per_epoch, desc=f"stage {stage}", unit="batch")
        for epoch in range(start, n_ep):
            set_lr(opt, cfg, stage, epoch)
            sampler.set_epoch(epoch + 1000 * (stage - 1))
            dataset.set_epoch(stage, epoch)
            net.train()
            losses = []
            steps: Any = feature_batches(len(feats), rows_per_step, cfg.seed, epoch) if cached else loader
            for batch in steps:
                s = (feature_step(net, opt, feats, targets, batch, cfg) if cached
                     else train_step(model, net, opt, batch, stage, cfg, len(train_idx), di.device))
                losses.append(s["loss"])
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(epoch=f"{epoch + 1}/{n_ep}", loss=f"{s['loss']:.3f}")
            entry: dict[str, Any] = {"stage": stage, "epoch": epoch + 1, "train_loss": float(np.mean(losses)),
                                     "minutes": minutes0 + (time.perf_counter() - t0) / 60.0}
            if di.rank == 0:
                if len(val_idx):
                    pred = predict_frames(net, frames, val_idx, cfg.crop_px, device=di.device)
                    et, er = pose_errors(pred, frames.T_map_base[val_idx])
                    entry.update(val_median_m=float(np.median(et)), val_mean_m=float(np.mean(et)),
                                 val_median_deg=float(np.median(er)))
                    if bar is not None:
                        bar.set_postfix(epoch=f"{epoch + 1}/{n_ep}", loss=f"{entry['train_loss']:.3f}",
                                        val_m=f"{entry['val_median_m']:.2f}")
                history.append(entry)
                complete = epoch + 1 == n_ep and (stage == 2 or cfg.stage2.epochs == 0)
                save_checkpoint(out, run_meta(cfg, extra_meta, net, stage, epoch + 1, complete, history),
                                {"model": net.state_dict(), "optimizer": opt.state_dict(),
                                 "torch_rng": torch.get_rng_state(), "numpy_rng": numpy_rng_state()})
                log.info("stage %d epoch %d/%d: %s", stage, epoch + 1, n_ep,
                         ", ".join(f"{k} {v:.3f}" for k, v in entry.items() if isinstance(v, float)))
                if on_epoch is not None:
                    on_epoch(entry)
            else:
                history.append(entry)
            done_this_call += 1
            if stop_after_epochs is not None and done_this_call >= stop_after_epochs:
                if bar is not None:
                    bar.close()
                return net
        if bar is not None:
            bar.close()
        del model
        gc.collect()  # a stage's DDP reducer must be gone before the next stage wraps the net again
    net.eval()
    return net


def _one_line(e: BaseException, limit: int = 300) -> str:
    """`e` as one line of at most `limit` characters (pydantic and load_state_dict write several)."""
    text = validation_fields(e) if isinstance(e, ValidationError) else " ".join(str(e).split())
    text = f"{type(e).__name__}: {text}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_model(path: str | os.PathLike[str], device: str = "cpu") -> tuple[PoseNet, dict[str, Any]]:
    """A trained model for inference (eval mode) and its metadata; ModelError naming the file on a bad one.

    A matching SHA-256 (load_checkpoint) proves the bytes intact, not that `hyloc gp train` wrote them: a re-hashed
    file must still hold a stage, a config and a state_dict that fit each other, or it is refused here."""
    meta, state = load_checkpoint(path)
    return model_from_checkpoint(path, meta, state, device), meta


def model_from_checkpoint(path: str | os.PathLike[str], meta: dict[str, Any], state: dict[str, Any],
                          device: str = "cpu") -> PoseNet:
    """The PoseNet of a loaded checkpoint (load_checkpoint's meta, state), checked as load_model says."""
    if meta.get("kind") != KIND:
        raise ModelError(f"{path}: expected a {KIND} checkpoint, found kind {meta.get('kind')!r}")
    stage = meta.get("stage")
    if type(stage) is not int or stage not in (1, 2):  # type(): a bool is an int, 2.0 or "2" were never written
        raise ModelError(f"{path}: meta.stage: expected 1 or 2, found {stage!r}")
    weights = state.get("model")
    if not isinstance(weights, dict):
        raise ModelError(f"{path}: state.model: expected a PoseNet state_dict (named tensors), found "
                         f"{type(weights).__name__}")
    others = [f"{k!r}: {type(v).__name__}" for k, v in weights.items()
              if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if others:
        raise ModelError(f"{path}: state.model: expected a PoseNet state_dict (named tensors), found other entries "
                         f"{', '.join(others[:3])}")
    nan = sorted(k for k, v in weights.items() if v.is_floating_point() and bool(torch.isnan(v).any()))
    if nan:  # (inf is legitimate: the GP constraints' upper bounds)
        raise ModelError(f"{path}: state.model: expected no NaN weights, found NaN in {nan[:3]}")
    try:
        cfg = GpTrainConfig.model_validate(meta.get("config"))
    except ValidationError as e:
        raise ModelError(f"{path}: meta.config: invalid GpTrainConfig ({_one_line(e)})") from e
    try:
        net = PoseNet(cfg.model)
        net.load_state_dict(weights)
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        raise ModelError(f"{path}: checkpoint does not match its own config ({_one_line(e)})") from e
    net.stage = stage
    return net.to(device).eval()
