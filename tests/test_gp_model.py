"""The two network presets: the CPU `small` one's cost, and a smoke test of the `paper` one (ResNet-50 widths)."""

from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from services.gp.config import preset
from services.gp.model import Bottleneck, PoseNet

torch.set_num_threads(1)


def test_small_preset_cost_and_the_input_pool() -> None:
    """The `small` network is 57 MFLOP on the full 0.5 m/px crop; the preset max-pools its input to 1 m/px
    first (bench/RESULTS.md: 4x faster epochs, lower error in the same minutes), a quarter of that cost."""
    cfg = preset("small")

    def mflop(input_pool: int) -> float:
        net = PoseNet(cfg.model.model_copy(update={"input_pool": input_pool})).eval()
        with FlopCounterMode(display=False) as fc, torch.no_grad():
            f, q = net.features(torch.zeros(1, 1, cfg.crop_px, cfg.crop_px, dtype=torch.uint8))
        assert f.shape == (1, cfg.model.feature_dim) and q.shape == (1, 4)
        return float(fc.get_total_flops()) / 1e6

    assert cfg.model.input_pool == 2
    full, pooled = mflop(1), mflop(2)
    assert 50 <= full <= 100, f"small network: {full:.1f} MFLOP per {cfg.crop_px} px crop"
    assert 0.2 * full <= pooled <= 0.35 * full, f"pooled input: {pooled:.1f} MFLOP against {full:.1f}"


def test_paper_preset_smoke() -> None:
    """ResNet-50 stages (3, 4, 6, 3 bottlenecks to 2048 channels), 6 x 128 context, MLP 4096-4096-128, 350
    inducing points; one stage-1 forward/backward and one GP prediction on a 300 x 300 crop."""
    cfg = preset("paper")
    assert (cfg.stage1.epochs, cfg.stage1.lr, cfg.stage1.lr_decay, cfg.stage1.grad_clip, cfg.stage1.lr_floor) == (
        200, 1e-4, 0.95, 5.0, 1e-7)
    assert (cfg.stage2.epochs, cfg.stage2.lr, cfg.stage2_fc_lr_scale, cfg.stage2_context_lr_scale) == (
        100, 1e-3, 0.1, 0.01)
    torch.manual_seed(0)
    net = PoseNet(cfg.model)
    blocks = [m for m in net.backbone.modules() if isinstance(m, Bottleneck)]
    assert len(blocks) == 16 and net.backbone.out_channels == 2048
    assert net.cfg.inducing_points == 350 and [m.out_features for m in net.mlp if hasattr(m, "out_features")] == [
        4096, 4096, 128]
    x = torch.randint(0, 255, (2, 1, cfg.crop_px, cfg.crop_px), dtype=torch.uint8)
    p, q = net(x)
    assert isinstance(p, torch.Tensor) and p.shape == (2, 3) and q.shape == (2, 4)
    (p.square().sum() + q.sum()).backward()
    assert net.backbone.body[0].weight.grad is not None
    net.stage = 2
    with torch.no_grad():
        net.init_gp(torch.randn(400, cfg.model.feature_dim))
    pred = net.predict(x[:1])
    assert pred.variance is not None and pred.variance.shape == (1, 3) and bool((pred.variance > 0).all())
