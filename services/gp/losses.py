"""The paper's losses (DESIGN §7 gp) and the two stages' parameter groups.

Stage 1: L = ||p^ - p||_2 + lam (1 - <q^, q>^2) per frame, plus the geometric-consistency loss, the
same L on the relative pose (T^_a)^-1 T^_b against (T_a)^-1 T_b of a frame pair k in [1, 10] apart.
Positions in metres, quaternions (x, y, z, w). Stage 2: -ELBO of the SVGP on normalised positions plus
lam times the angular loss; the backbone is frozen, the FC layers and the context stack train at
reduced learning rates.
"""

from __future__ import annotations

from typing import Any

import gpytorch
import torch
from torch import Tensor
from torch import distributed as dist
from torch.distributed import nn as dist_nn

from services.gp.config import GpTrainConfig
from services.gp.model import PoseNet


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate of (..., 4) xyzw quaternions."""
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b of (..., 4) xyzw quaternions."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + torch.cross(av, bv, dim=-1)
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat([v, w], dim=-1)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate (..., 3) vectors by unit (..., 4) xyzw quaternions: v + 2w(u x v) + 2u x (u x v)."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def angular_loss(q_hat: Tensor, q: Tensor) -> Tensor:
    """1 - <q^, q>^2 per row (sign-invariant: q and -q are the same rotation), (N,)."""
    return 1.0 - (q_hat * q).sum(-1) ** 2


def pose_loss(p_hat: Tensor, q_hat: Tensor, p: Tensor, q: Tensor, lam: float) -> Tensor:
    """Mean over the batch of ||p^ - p||_2 + lam (1 - <q^, q>^2); p in metres (N, 3), q (N, 4)."""
    return (torch.linalg.vector_norm(p_hat - p, dim=-1) + lam * angular_loss(q_hat, q)).mean()


def relative(p_a: Tensor, q_a: Tensor, p_b: Tensor, q_b: Tensor) -> tuple[Tensor, Tensor]:
    """T_a^-1 T_b as (translation in a's frame (N, 3), quaternion (N, 4))."""
    qa_inv = quat_conj(q_a)
    return quat_rotate(qa_inv, p_b - p_a), quat_mul(qa_inv, q_b)


def consistency_loss(p_hat: tuple[Tensor, Tensor], q_hat: tuple[Tensor, Tensor],
                     p: tuple[Tensor, Tensor], q: tuple[Tensor, Tensor], lam: float) -> Tensor:
    """The paper's L_C: pose_loss of the predicted relative pose of a pair against the true one."""
    t_hat, r_hat = relative(p_hat[0], q_hat[0], p_hat[1], q_hat[1])
    t, r = relative(p[0], q[0], p[1], q[1])
    return pose_loss(t_hat, r_hat, t, r, lam)


def kernel_alignment_loss(f: Tensor, p: Tensor, sigma_m: float) -> Tensor:
    """Pull the RBF kernel of features towards an RBF kernel of positions (not in the paper).

    f (N, D) learned features (unit lengthscale), p (N, 3) positions in metres. Over the pairs i < j of
    the batch: (exp(-|f_i - f_j|^2 / 2) - exp(-|p_i - p_j|^2 / (2 sigma^2)))^2, the mean over "near"
    pairs (|p_i - p_j| < 3 sigma: the partners of the frame pairs, mostly) plus the mean over the far
    ones, so a random batch's many far pairs do not drown the few near ones. What it buys the GP: its
    kernel on features then behaves like a kernel on map positions, a smooth thing to regress on.
    """
    n = f.shape[0]
    iu = torch.triu_indices(n, n, 1, device=f.device)
    df2 = (f[iu[0]] - f[iu[1]]).square().sum(-1)
    dp2 = (p[iu[0]] - p[iu[1]]).square().sum(-1)
    err = (torch.exp(-0.5 * df2) - torch.exp(-0.5 * dp2 / sigma_m**2)).square()
    near = dp2 < (3.0 * sigma_m) ** 2
    terms = [err[m].mean() for m in (near, ~near) if bool(m.any())]
    return torch.stack(terms).sum() if terms else f.sum() * 0.0


def global_batch(feats: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
    """Under DDP, this process's rows joined with every other's (gradients flow back to each), else as given.

    A pairwise term over a batch is not a mean of per-frame terms: on shards it would miss every pair across
    processes. On the gathered batch each process computes the same term; the all-gather's backward sums its W
    copies of the gradient and DDP's average divides by W, so the step equals the single-process one.
    """
    if not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
        return feats, p
    return (torch.cat(dist_nn.all_gather(feats)), torch.cat(dist_nn.all_gather(p.contiguous())))


def stage1_loss(model: Any, images: tuple[Tensor, Tensor], p: tuple[Tensor, Tensor], q: tuple[Tensor, Tensor],
                cfg: GpTrainConfig, net: PoseNet) -> tuple[Tensor, dict[str, float]]:
    """Stage-1 loss of a batch of pairs. `model` is the net or its DDP wrapper (called), `net` the net itself.

    images: (anchor, partner) each (B, 1, C, C); p in metres (B, 3); q (B, 4).
    """
    b = images[0].shape[0]
    p_norm, q_hat, feats = model(torch.cat(images, 0), with_features=True)
    p_hat = net.to_metres(p_norm)
    pa, pb = p_hat[:b], p_hat[b:]
    qa, qb = q_hat[:b], q_hat[b:]
    p_all = torch.cat(p, 0)
    l_abs = pose_loss(p_hat, q_hat, p_all, torch.cat(q, 0), cfg.lam)
    l_con = consistency_loss((pa, pb), (qa, qb), p, q, cfg.lam)
    loss = l_abs + cfg.consistency_weight * l_con
    stats = {"abs": float(l_abs.detach()), "cons": float(l_con.detach())}
    if cfg.metric_weight > 0:
        l_met = kernel_alignment_loss(*global_batch(feats, p_all), cfg.metric_sigma_m)
        loss = loss + cfg.metric_weight * l_met
        stats["metric"] = float(l_met.detach())
    return loss, {"loss": float(loss.detach()), **stats}


def stage2_loss(model: Any, images: tuple[Tensor, Tensor], p: tuple[Tensor, Tensor], q: tuple[Tensor, Tensor],
                cfg: GpTrainConfig, net: PoseNet, num_data: int) -> tuple[Tensor, dict[str, float]]:
    """Stage-2 loss: -ELBO (per frame) of the SVGP on normalised positions + lam * angular loss."""
    f_dist, q_hat = model(torch.cat(images, 0))
    mll = gpytorch.mlls.VariationalELBO(net.likelihood, net.gp, num_data=num_data)
    y = net.to_norm(torch.cat(p, 0))
    l_elbo = -mll(f_dist, y)
    l_ang = angular_loss(q_hat, torch.cat(q, 0)).mean()
    loss = l_elbo + cfg.lam * l_ang
    return loss, {"loss": float(loss.detach()), "elbo": float(-l_elbo.detach()), "ang": float(l_ang.detach())}


def stage2_feature_loss(net: PoseNet, feats: Tensor, y: Tensor, num_data: int) -> tuple[Tensor, dict[str, float]]:
    """Stage-2 loss of the GP head alone: -ELBO (per frame) at fixed features (B, D), normalised positions (B, 3)
    (the network frozen: the angular term has nothing left to train)."""
    mll = gpytorch.mlls.VariationalELBO(net.likelihood, net.gp, num_data=num_data)
    loss = -mll(net.gp(feats), y)
    return loss, {"loss": float(loss.detach()), "elbo": float(-loss.detach())}


def stage_param_groups(net: PoseNet, stage: int, cfg: GpTrainConfig) -> list[dict[str, Any]]:
    """Set requires_grad for `stage` and return the optimiser's parameter groups (lr = the stage's base lr x scale).

    Stage 1 trains backbone, context stack, MLP, both branches and the linear position head; the GP and
    its likelihood are frozen. Stage 2 freezes the backbone and the stage-1 position head and trains the
    GP and likelihood (x1), the FC layers (x stage2_fc_lr_scale) and the context stack (x stage2_context_lr_scale);
    a scale of 0 leaves that group frozen.
    """
    for p in net.parameters():
        p.requires_grad_(False)
    if stage == 1:
        mods = [net.backbone, net.context, *net.fc_modules(), net.pos_head]
        groups: list[dict[str, Any]] = [{"params": [p for m in mods for p in m.parameters()], "lr_scale": 1.0}]
    else:
        groups = [
            {"params": [*net.gp.parameters(), *net.likelihood.parameters()], "lr_scale": 1.0},
            {"params": [p for m in net.fc_modules() for p in m.parameters()], "lr_scale": cfg.stage2_fc_lr_scale},
            {"params": list(net.context.parameters()), "lr_scale": cfg.stage2_context_lr_scale},
        ]
    groups = [g for g in groups if g["lr_scale"] > 0]  # scale 0: frozen in this stage
    base = cfg.stage1.lr if stage == 1 else cfg.stage2.lr
    for g in groups:
        for p in g["params"]:
            p.requires_grad_(True)
        g["lr"] = base * g["lr_scale"]
    net.stage = stage
    return [g for g in groups if g["params"]]


def lr_at(cfg: GpTrainConfig, stage: int, epoch: int) -> float:
    """Base learning rate of `stage` in `epoch` (0-based): lr * decay^epoch, never under the floor."""
    s = cfg.stage1 if stage == 1 else cfg.stage2
    return max(s.lr * s.lr_decay**epoch, s.lr_floor)
