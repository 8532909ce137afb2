"""The System 1 network (DESIGN §7 gp): ResNet-style backbone -> context stack -> MLP -> two branches.

Position branch: learned features f (feature_dim) -> a linear regressor in stage 1, and in stage 2 a
gpytorch SVGP on f. The SVGP is ONE GP shared by x, y and z: one set of learned inducing locations
and one RBF kernel (ScaleKernel) on f, with a separate variational mean/covariance per axis
(`IndependentMultitaskVariationalStrategy` over a `VariationalStrategy` whose variational
distribution has batch shape [3] but whose inducing points and kernel are unbatched). Why: "which
places look alike" is one notion for all three coordinates, so they share the kernel and the inducing
locations; a full multitask (LMC) covariance between axes buys nothing for a diagonal seed covariance.
Quaternion branch: a 4-vector normalised to unit length.

Inputs are BEV crops, (N, 1, H, W) uint8 (or float in [0, 1]). Positions are predicted in the `map`
frame, metres, via the training poses' per-axis mean/std (`PositionNorm`) so the GP prior (zero-ish
mean, unit scale) is sensible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gpytorch
import torch
from torch import Tensor, nn
from torch.nn import functional as F  # noqa: N812 (torch's own idiom)

from services.gp.config import BackboneConfig, ModelConfig


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    g = min(groups, channels)
    while channels % g:
        g -= 1
    return nn.GroupNorm(g, channels)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual (ResNet-18/34 block)."""

    expansion = 1

    def __init__(self, c_in: int, width: int, stride: int, groups: int) -> None:
        super().__init__()
        c_out = width * self.expansion
        self.conv1 = nn.Conv2d(c_in, width, 3, stride, 1, bias=False)
        self.n1 = _norm(width, groups)
        self.conv2 = nn.Conv2d(width, c_out, 3, 1, 1, bias=False)
        self.n2 = _norm(c_out, groups)
        self.down: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _norm(c_out, groups))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.n1(self.conv1(x)))
        y = self.n2(self.conv2(y))
        return F.relu(y + self.down(x))


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3, 1x1 expand (x4) with a residual (ResNet-50 block; `width` = the output width)."""

    expansion = 4

    def __init__(self, c_in: int, width: int, stride: int, groups: int) -> None:
        super().__init__()
        mid = max(1, width // self.expansion)
        self.conv1 = nn.Conv2d(c_in, mid, 1, bias=False)
        self.n1 = _norm(mid, groups)
        self.conv2 = nn.Conv2d(mid, mid, 3, stride, 1, bias=False)
        self.n2 = _norm(mid, groups)
        self.conv3 = nn.Conv2d(mid, width, 1, bias=False)
        self.n3 = _norm(width, groups)
        self.down: nn.Module = nn.Identity()
        if stride != 1 or c_in != width:
            self.down = nn.Sequential(nn.Conv2d(c_in, width, 1, stride, bias=False), _norm(width, groups))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.n1(self.conv1(x)))
        y = F.relu(self.n2(self.conv2(y)))
        y = self.n3(self.conv3(y))
        return F.relu(y + self.down(x))


class Backbone(nn.Module):
    """Stem (conv stride 2, optional max-pool) then stages of blocks; stage i > 0 halves the resolution."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.Conv2d(1, cfg.stem_width, cfg.stem_kernel, 2, cfg.stem_kernel // 2, bias=False),
            _norm(cfg.stem_width, cfg.norm_groups), nn.ReLU(inplace=True)]
        if cfg.stem_pool:
            layers.append(nn.MaxPool2d(3, 2, 1))
        c = cfg.stem_width
        for i, (w, n) in enumerate(zip(cfg.widths, cfg.blocks, strict=True)):
            for j in range(n):
                stride = 2 if (i > 0 and j == 0) else 1
                if cfg.block == "basic":
                    layers.append(BasicBlock(c, w, stride, cfg.norm_groups))
                    c = w
                else:
                    layers.append(Bottleneck(c, w, stride, cfg.norm_groups))
                    c = w
        self.body = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.body(x)
        return out


class ContextStack(nn.Module):
    """`n` 3x3 conv layers of `width` filters (the paper: 6 x 128) on the backbone's feature map."""

    def __init__(self, c_in: int, n: int, width: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for _ in range(n):
            layers += [nn.Conv2d(c_in, width, 3, 1, 1), nn.ReLU(inplace=True)]
            c_in = width
        self.body = nn.Sequential(*layers)
        self.out_channels = c_in

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.body(x)
        return out


class PositionSVGP(gpytorch.models.ApproximateGP):
    """One sparse variational GP for x, y, z: shared inducing locations (learned) and RBF kernel."""

    def __init__(self, inducing: Tensor) -> None:
        m = inducing.shape[0]
        vd = gpytorch.variational.CholeskyVariationalDistribution(m, batch_shape=torch.Size([3]))
        # jitter 1e-3 (gpytorch: 1e-4 in float32): neighbouring frames give nearly equal inducing points
        base = gpytorch.variational.VariationalStrategy(self, inducing, vd, learn_inducing_locations=True,
                                                        jitter_val=1e-3)
        super().__init__(gpytorch.variational.IndependentMultitaskVariationalStrategy(base, num_tasks=3))
        self.mean_module = gpytorch.means.ConstantMean(batch_shape=torch.Size([3]))
        self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())

    def forward(self, x: Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def farthest_points(feats: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """m rows of feats (N, D) spread by greedy farthest-point sampling, from row 0 (deterministic), and the
    row each came from (m,).

    With fewer than m distinct rows, the rest are copies moved by a seeded offset of 1e-2 of the median
    spacing, so K_zz stays well conditioned."""
    n = feats.shape[0]
    chosen = [0]
    d = torch.cdist(feats, feats[:1]).squeeze(1)
    while len(chosen) < min(m, n):
        i = int(torch.argmax(d))
        if float(d[i]) <= 0.0:
            break  # only duplicates left
        chosen.append(i)
        d = torch.minimum(d, torch.cdist(feats, feats[i:i + 1]).squeeze(1))
    rows = torch.tensor(chosen, dtype=torch.long)
    z = feats[rows]
    if len(chosen) < m:
        g = torch.Generator(device="cpu").manual_seed(0)
        nn_d = torch.cdist(z, z) + torch.diag(torch.full((len(chosen),), float("inf")))
        scale = float(nn_d.min(1).values.median()) if len(chosen) > 1 else 1.0
        pick = torch.arange(m - len(chosen)) % len(chosen)
        z = torch.cat([z, z[pick] + 1e-2 * scale * torch.randn((len(pick), z.shape[1]), generator=g).to(z)])
        rows = torch.cat([rows, rows[pick]])
    return z, rows


@dataclass
class Prediction:
    """Per-frame prediction in `map`: position (N, 3) m, quaternion (N, 4) xyzw, and from the GP (None in
    stage 1) the per-axis predictive variance (N, 3) m^2 (latent + likelihood noise: what a seed's covariance
    is) and the latent variance alone (the GP's uncertainty about its mean: it grows away from the training
    features, where the noise does not)."""

    position: Tensor
    variance: Tensor | None
    quaternion: Tensor
    latent_variance: Tensor | None = None
    features: Tensor | None = None  # (N, feature_dim): the GP's input, when asked for (the multimodal seed)
    turned: Tensor | None = None  # (N,) bool: served from the BEV turned 180° (services.gp.turned), when chosen


class PoseNet(nn.Module):
    """The whole System 1 model. `stage` 1: linear position head; `stage` 2: the SVGP head.

    Buffers `pos_mean`/`pos_std` (3,) hold the normalisation of position targets (metres); the
    network and GP work in normalised units, `predict` returns metres in `map`.
    """

    def __init__(self, cfg: ModelConfig, pos_mean: Tensor | None = None, pos_std: Tensor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg.backbone)
        self.context = ContextStack(self.backbone.out_channels, cfg.context_layers, cfg.context_width)
        self.pool = nn.AdaptiveAvgPool2d(cfg.pool)
        mlp: list[nn.Module] = []
        c = self.context.out_channels * cfg.pool * cfg.pool
        for w in cfg.mlp:
            mlp += [nn.Linear(c, w), nn.ReLU(inplace=True)]
            c = w
        self.mlp = nn.Sequential(*mlp)
        self.pos_branch = nn.Linear(c, cfg.feature_dim)
        self.pos_head = nn.Linear(cfg.feature_dim, 3)
        self.quat_branch = nn.Linear(c, 4)
        # placeholder inducing points; `init_gp` puts them at real features before stage 2
        self.gp = PositionSVGP(torch.randn(cfg.inducing_points, cfg.feature_dim))
        # per-axis noise only: a global noise term on top would be one more variance nobody fits well
        self.likelihood = gpytorch.likelihoods.MultitaskGaussianLikelihood(num_tasks=3, rank=0, has_global_noise=False)
        self.register_buffer("pos_mean", torch.zeros(3) if pos_mean is None else pos_mean.float().clone())
        self.register_buffer("pos_std", torch.ones(3) if pos_std is None else pos_std.float().clone())
        self.stage = 1

    # -- parameter groups of the two stages (DESIGN §7): used to freeze and to set learning rates
    def fc_modules(self) -> list[nn.Module]:
        return [self.mlp, self.pos_branch, self.quat_branch]

    def features(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 1, H, W) images -> GP features (N, feature_dim) and unit quaternions (N, 4)."""
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images
        if self.cfg.input_pool > 1:
            x = F.max_pool2d(x, self.cfg.input_pool)
        h = self.mlp(torch.flatten(self.pool(self.context(self.backbone(x))), 1))
        q = F.normalize(self.quat_branch(h), dim=1)
        return self.pos_branch(h), q

    def forward(self, images: Tensor, with_features: bool = False) -> tuple[Any, ...]:
        """Stage 1: (normalised positions (N, 3), quaternions); stage 2: (the GP's latent MVN, quaternions);
        with_features: the GP features (N, feature_dim) as a third element (through DDP's forward, so the
        gradients of a loss on them are reduced too)."""
        f, q = self.features(images)
        head = self.pos_head(f) if self.stage == 1 else self.gp(f)
        return (head, q, f) if with_features else (head, q)

    def norm_stats(self) -> tuple[Tensor, Tensor]:
        """Position normalisation: per-axis mean and std of the training positions (3,) each, metres."""
        return self.get_buffer("pos_mean"), self.get_buffer("pos_std")

    def to_metres(self, p_norm: Tensor) -> Tensor:
        mean, std = self.norm_stats()
        return p_norm * std + mean

    def to_norm(self, p_m: Tensor) -> Tensor:
        mean, std = self.norm_stats()
        return (p_m - mean) / std

    @torch.no_grad()
    def init_gp(self, feats: Tensor, noise: float = 0.01, positions_m: Tensor | None = None) -> None:
        """Start stage 2 from the stage-1 regressor, not from the prior (the GP is sensitive to its start).

        feats (N, feature_dim): features of training frames; the M inducing points are M of them spread
        by farthest-point sampling (no duplicates: a robot standing still gives identical frames). The
        RBF lengthscale is the median distance of one to its nearest neighbour; the (whitened)
        variational mean is the stage-1 head's prediction there, its covariance small (0.01^2 I): near
        the training features the GP starts confident and as good as stage 1, far from them it reverts
        to the prior (unit variance in normalised units: the spread of the training positions).
        `noise`: initial per-axis likelihood noise. positions_m (N, 3): the frames' true positions in
        metres; given, the variational mean starts from them instead of the stage-1 head (`gp_init: labels`).
        """
        base = self.gp.variational_strategy.base_variational_strategy
        m = base.inducing_points.shape[0]
        z, rows = farthest_points(feats.to(base.inducing_points), m)
        base.inducing_points.copy_(z)
        d = torch.cdist(z, z) + torch.diag(torch.full((m,), float("inf"), dtype=z.dtype, device=z.device))
        nn_d = d.min(1).values
        # the spacing of neighbouring inducing points: a local interpolator, uncertain between far-apart features
        ls = nn_d[torch.isfinite(nn_d)].median() if m > 1 else torch.tensor(1.0)
        self.gp.covar_module.base_kernel.lengthscale = ls.clamp_min(1e-3)
        self.gp.covar_module.outputscale = torch.tensor(1.0)
        self.gp.mean_module.constant.zero_()
        K = self.gp.covar_module(z).to_dense() + base.jitter_val * torch.eye(m, dtype=z.dtype, device=z.device)
        L = torch.linalg.cholesky(K)
        # (3, M) normalised targets at the inducing points: the stage-1 head's predictions or the true positions
        target = (self.pos_head(z) if positions_m is None else self.to_norm(positions_m.to(z)[rows.to(z.device)])).T
        vd = base._variational_distribution
        vd.variational_mean.copy_(torch.linalg.solve_triangular(L, target[..., None], upper=False)[..., 0])
        vd.chol_variational_covar.copy_(0.01 * torch.eye(m, dtype=z.dtype, device=z.device).expand(3, m, m))
        self.likelihood.task_noises = torch.full((3,), noise, dtype=z.dtype, device=z.device)
        # without this flag gpytorch re-initialises the variational distribution from the prior (plus
        # random jitter) on the first call, discarding the start above and making loads non-reproducible
        base.variational_params_initialized.fill_(1)

    _gp_cache_key: tuple[tuple[int, int], ...] | None = None
    _gp_cache_val: dict[str, Tensor]

    def _gp_cache(self) -> dict[str, Tensor]:
        """Inference constants of the SVGP, recomputed only when a GP parameter changed (tensor versions)."""
        base = self.gp.variational_strategy.base_variational_strategy
        vd = base._variational_distribution
        kern = self.gp.covar_module
        params = [base.inducing_points, vd.variational_mean, vd.chol_variational_covar, kern.raw_outputscale,
                  kern.base_kernel.raw_lengthscale, self.gp.mean_module.raw_constant]
        key = tuple((id(t), t._version) for t in params)
        if self._gp_cache_key != key:
            z = base.inducing_points.double()
            ls = kern.base_kernel.lengthscale.double().reshape(())
            os_ = kern.outputscale.double().reshape(())
            m = z.shape[0]
            zs = z / ls
            K = os_ * torch.exp(-0.5 * torch.cdist(zs, zs).square())
            # as gpytorch: the variational strategy's jitter, Cholesky in float64
            K = K + base.jitter_val * torch.eye(m, dtype=K.dtype, device=K.device)
            L = torch.linalg.cholesky(K)
            C = vd.chol_variational_covar.double().tril()
            self._gp_cache_val = {"zs": zs, "ls": ls, "os": os_, "L": L, "m": vd.variational_mean.double().T,
                                  "C": C, "const": self.gp.mean_module.constant.double().reshape(3),
                                  "jitter": torch.tensor(base.jitter_val, dtype=torch.float64)}
            self._gp_cache_key = key
        return self._gp_cache_val

    @property
    def lengthscale(self) -> float:
        """The GP kernel's RBF lengthscale (feature units)."""
        return float(self.gp.covar_module.base_kernel.lengthscale.detach().reshape(()))

    def gp_fast(self, f: Tensor) -> tuple[Tensor, Tensor]:
        """The SVGP's latent mean and variance (N, 3) in normalised units at features f (N, D), eval mode.

        The same algebra as gpytorch's whitened VariationalStrategy (W = L^-1 k_zx; mean W^T m + c;
        variance k_xx - |W|^2 + |C^T W|^2 with S = C C^T) on cached L, m and C, without the
        linear-operator machinery that costs ~7 ms per frame at batch 1 (bench/gp.py).
        """
        c = self._gp_cache()
        kzx = c["os"] * torch.exp(-0.5 * torch.cdist(c["zs"], f.double() / c["ls"]).square())  # (M, N)
        W = torch.linalg.solve_triangular(c["L"], kzx, upper=False)  # (M, N)
        mean = W.T @ c["m"] + c["const"]  # (N, 3)
        CtW = c["C"].mT @ W  # (3, M, N)
        var = c["os"] + c["jitter"] - W.square().sum(0) + CtW.square().sum(1)  # (3, N); gpytorch jitters K_xx too
        return mean.to(f.dtype), var.T.clamp_min(0).to(f.dtype)

    @torch.no_grad()
    def predict(self, images: Tensor, exact: bool = False, with_features: bool = False) -> Prediction:
        """Inference (eval mode): position and per-axis predictive variance in metres.

        exact=True runs gpytorch's own predictive path (fast_pred_var) instead of `gp_fast`; the tests
        pin the two to each other. with_features: the GP features too (Prediction.features)."""
        # toggle modes only when needed: gpytorch drops its cached K_zz Cholesky on every train()/eval()
        was_training = self.training
        if was_training:
            self.eval()
        try:
            f, q = self.features(images)
            fo = f if with_features else None
            if self.stage == 1:
                return Prediction(self.to_metres(self.pos_head(f)), None, q, features=fo)
            s2 = self.norm_stats()[1] ** 2
            if exact:
                with gpytorch.settings.fast_pred_var():
                    latent = self.gp(f)
                    out = self.likelihood(latent)
                return Prediction(self.to_metres(out.mean), out.variance * s2, q, latent.variance * s2, fo)
            mean, var = self.gp_fast(f)
            noise = self.likelihood.task_noises.reshape(1, 3)
            return Prediction(self.to_metres(mean), (var + noise) * s2, q, var * s2, fo)
        finally:
            if was_training:
                self.train()
