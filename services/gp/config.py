"""Configuration of System 1: the network, the GP head and the two training stages (DESIGN §7 gp).

Two presets. `small`: a CPU network of 57 MFLOP per 150 x 150 crop of the 200 x 200 `small` BEV, run on
that crop max-pooled to 1 m/px (17 MFLOP); a kernel-alignment term beside the paper's losses; stage 2
trains the GP head alone on cached features (bench/RESULTS.md, System 1). `paper`: ResNet-50 widths and
the paper's optimiser settings: stage 1 Adam 200 epochs, lr 1e-4 x0.95 per epoch, gradient clip 5.0, lr
floor 1e-7; stage 2 100 epochs, lr 1e-3 x0.95, FC layers x0.1, context stack x0.01, 350 inducing points.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from common.config import ServiceConfig
from common.errors import ConfigError


class BackboneConfig(ServiceConfig):
    """ResNet-style backbone: a stem, then one stage per entry of `widths` (stride 1 first, then 2)."""

    block: Literal["basic", "bottleneck"] = "basic"
    stem_width: int = Field(default=16, ge=1)
    stem_kernel: int = Field(default=5, ge=1)
    stem_pool: bool = True
    widths: list[int] = Field(default_factory=lambda: [16, 32, 64, 128], min_length=1)
    blocks: list[int] = Field(default_factory=lambda: [1, 1, 1, 1], min_length=1)
    #: GroupNorm groups (capped by the channel count). GroupNorm, not BatchNorm: the result of a step
    #: does not depend on how a global batch is split over DDP processes, and small CPU batches are fine.
    norm_groups: int = Field(default=8, ge=1)

    @model_validator(mode="after")
    def _same_length(self) -> BackboneConfig:
        if len(self.widths) != len(self.blocks):
            raise ValueError(f"widths ({len(self.widths)} stages) and blocks ({len(self.blocks)}) differ in length")
        return self


class ModelConfig(ServiceConfig):
    """Backbone -> context stack -> pooled flatten -> MLP -> position (GP) and quaternion branches."""

    backbone: BackboneConfig = Field(default_factory=lambda: BackboneConfig())
    context_layers: int = Field(default=2, ge=0)
    context_width: int = Field(default=64, ge=1)
    #: the context stack's output is average-pooled to pool x pool before the MLP: keeps where
    #: structures lie around the robot (a global pool would throw the geometry away).
    pool: int = Field(default=3, ge=1)
    mlp: list[int] = Field(default_factory=lambda: [256, 128], min_length=1)
    #: dimension of the learned features the GP's RBF kernel sees
    feature_dim: int = Field(default=32, ge=1)
    inducing_points: int = Field(default=350, ge=1)
    #: max-pool the BEV by this factor before the backbone (1 = off). Max, not mean: a pixel keeps the
    #: tallest structure in it. 2 on the `small` BEV = 1 m/px, a quarter of the backbone's FLOPs: on 2 cores
    #: it trained 4x faster per epoch and to a lower error in the same minutes (bench/RESULTS.md, System 1).
    input_pool: int = Field(default=2, ge=1)


class StageConfig(ServiceConfig):
    epochs: int = Field(..., ge=0)
    lr: float = Field(..., gt=0)
    lr_decay: float = Field(default=0.95, gt=0, le=1)
    lr_floor: float = Field(default=1e-7, ge=0)
    grad_clip: float | None = Field(default=5.0, gt=0)
    #: this stage's GLOBAL batch (pairs); None = the run's batch_size. Stage 2 with a frozen network is
    #: cheap per pair and its ELBO gradient noisy in small batches, so the CPU preset uses larger ones.
    batch_size: int | None = Field(default=None, ge=1)


class GpTrainConfig(ServiceConfig):
    """Everything `hyloc gp train` needs; stored in every checkpoint as JSON."""

    preset: str = "small"
    model: ModelConfig = Field(default_factory=lambda: ModelConfig())
    #: BEV renderer preset of services.bev (the image the network is trained on and served with)
    bev_preset: Literal["small", "paper"] = "small"
    #: scans superimposed per BEV (the bev service's window)
    bev_scans: int = Field(default=10, ge=1)
    #: side of the square training crop and of the centre crop at inference, pixels
    crop_px: int = Field(default=150, ge=8)
    #: rotation augmentation about the robot: uniform in +-max_rotation_deg, with the matching yaw shift.
    #: Off by default (the paper crops only): on the small world +-30 deg slowed learning on 2 cores
    #: (bench/RESULTS.md, System 1); worth it where test sessions drive streets the other way round.
    max_rotation_deg: float = Field(default=0.0, ge=0, le=180)
    #: share of training views also turned by 180 deg (augment.random_view): a street seen as if driven the
    #: other way round, which the campus's later test sessions do and no crop or small turn shows (0 = off)
    reverse_probability: float = Field(default=0.0, ge=0, le=1)
    #: weight of the angular loss 1 - <q^, q>^2 against the position error in metres. Not given in the
    #: paper. 1 - <q^,q>^2 = sin^2(theta/2): 10 makes 3 deg weigh like ~7 mm; small, but its gradient
    #: reaches the separate quaternion branch untouched by the position term.
    lam: float = Field(default=10.0, ge=0)
    #: weight of the geometric-consistency loss on frame pairs k in [1, max_pair_gap] apart
    consistency_weight: float = Field(default=1.0, ge=0)
    #: weight of the kernel-alignment term (not in the paper; losses.kernel_alignment_loss): the GP's
    #: RBF kernel on the learned features is pulled towards an RBF kernel on the frames' positions with
    #: lengthscale metric_sigma_m, so "alike in feature space" means "near in the map" (0 = off)
    metric_weight: float = Field(default=1.0, ge=0)
    metric_sigma_m: float = Field(default=5.0, gt=0)
    #: what the SVGP's inducing outputs start from in stage 2: `labels` = the true (normalised) positions
    #: of the training frames chosen as inducing points, `head` = the stage-1 linear head's predictions there
    gp_init: Literal["labels", "head"] = "labels"
    max_pair_gap: int = Field(default=10, ge=1)
    #: every val_every-th training frame is held out for the per-epoch validation error
    val_every: int = Field(default=10, ge=2)
    #: only every frame_stride-th scan of a session becomes a training frame (consecutive scans overlap)
    #: (4 = about 1 m of driving between frames on the simulated campus)
    frame_stride: int = Field(default=4, ge=1)
    #: the GLOBAL batch (pairs), split over DDP processes
    batch_size: int = Field(default=16, ge=1)
    #: stage 1 of the `small` preset: 38 epochs of Adam at 3e-3 x 0.97 per epoch (measured, bench/RESULTS.md:
    #: about 4 s an epoch on the small world's 1 233 training frames on 2 quiet cores)
    stage1: StageConfig = Field(default_factory=lambda: StageConfig.model_validate(
        {"epochs": 38, "lr": 3e-3, "lr_decay": 0.97}))
    #: stage 2 of the `small` preset: the GP head alone (network frozen, see stage2_fc_lr_scale) on cached
    #: features, 30 epochs of 10 steps of 256 frames at a constant lr: about a minute
    stage2: StageConfig = Field(default_factory=lambda: StageConfig.model_validate(
        {"epochs": 30, "lr": 1e-2, "lr_decay": 1.0, "batch_size": 128}))
    #: stage-2 learning rates of the FC layers and the context stack relative to the GP's (the paper: 0.1,
    #: 0.01); 0 freezes them (the `small` preset: on 2 cores the ELBO's feature updates undid stage 1's
    #: place structure, bench/RESULTS.md)
    stage2_fc_lr_scale: float = Field(default=0.0, ge=0)
    stage2_context_lr_scale: float = Field(default=0.0, ge=0)
    #: floor of the per-axis std used to normalise position targets (z hardly varies on a campus)
    min_position_std_m: float = Field(default=1.0, gt=0)
    seed: int = 0
    device: Literal["cpu", "cuda"] = "cpu"
    threads: int | None = Field(default=None, ge=1)


PAPER: dict[str, object] = {
    "preset": "paper",
    "model": {"backbone": {"block": "bottleneck", "stem_width": 64, "stem_kernel": 7, "stem_pool": True,
                           "widths": [256, 512, 1024, 2048], "blocks": [3, 4, 6, 3], "norm_groups": 32},
              "context_layers": 6, "context_width": 128, "pool": 10, "mlp": [4096, 4096, 128], "feature_dim": 128,
              "inducing_points": 350, "input_pool": 1},
    "metric_weight": 0.0,
    "bev_preset": "paper", "crop_px": 300, "batch_size": 16, "frame_stride": 1,
    "stage1": {"epochs": 200, "lr": 1e-4, "lr_decay": 0.95, "lr_floor": 1e-7, "grad_clip": 5.0},
    "stage2": {"epochs": 100, "lr": 1e-3, "lr_decay": 0.95, "lr_floor": 1e-7, "grad_clip": 5.0},
    "stage2_fc_lr_scale": 0.1, "stage2_context_lr_scale": 0.01,
}


def preset(name: str) -> GpTrainConfig:
    """The named preset (`small` or `paper`); ConfigError for another name."""
    if name == "small":
        return GpTrainConfig.model_validate({"preset": "small"})
    if name == "paper":
        return GpTrainConfig.model_validate(PAPER)
    raise ConfigError(f"--preset: expected 'small' or 'paper', found {name!r}")
