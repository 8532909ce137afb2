"""DistributedDataParallel: one optimiser step on 2 CPU processes (gloo) equals the single-process step on
the same global batch, in stage 1 and in stage 2 (the SVGP head through DDP), parameters to 1e-5.

The step is SGD over the stages' own parameter groups and learning rates, not Adam: Adam's first step is
about lr * sign(g), so an all-reduce that rounds a near-zero gradient element the other way flips that
element's whole step (seen: 2 lr on a few context weights). SGD's step is linear in the gradient, so
equal parameters mean equal averaged gradients, which is what DDP must deliver.
"""

from __future__ import annotations

import gc
import socket
from pathlib import Path

import torch
import torch.multiprocessing as mp
from torch import distributed as dist

from services.gp.losses import stage_param_groups
from services.gp.train import DistInfo, build_model, train_step, wrap
from tests.test_gp_synth import tiny_config

GLOBAL_PAIRS = 8


def _global_batch() -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    b = GLOBAL_PAIRS
    imgs = [torch.randint(0, 255, (b, 1, 32, 32), generator=g, dtype=torch.uint8) for _ in range(2)]
    p = [torch.rand(b, 3, generator=g) * 40 for _ in range(2)]
    q = [torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=1) for _ in range(2)]
    return imgs[0], p[0], q[0], imgs[1], p[1], q[1]


def _two_stage_steps(di: DistInfo, shard: slice) -> list[dict[str, torch.Tensor]]:
    """One stage-1 step then one stage-2 step on batch[shard]; the parameters after each."""
    torch.set_num_threads(1)
    cfg = tiny_config()
    net = build_model(cfg.model, torch.tensor([20.0, 20.0, 0.0]), torch.tensor([10.0, 10.0, 1.0]), seed=0)
    batch = tuple(t[shard] for t in _global_batch())
    out = []
    opt: torch.optim.Optimizer = torch.optim.SGD(stage_param_groups(net, 1, cfg))
    model = wrap(net, di)
    train_step(model, net, opt, batch, 1, cfg, 100, di.device)
    out.append({k: v.detach().clone() for k, v in net.state_dict().items()})
    del model
    gc.collect()
    stage_param_groups(net, 2, cfg)
    g = torch.Generator().manual_seed(2)  # the same distinct images on every process
    init_images = torch.randint(0, 255, (cfg.model.inducing_points, 1, 32, 32), generator=g, dtype=torch.uint8)
    with torch.no_grad():
        net.init_gp(net.features(init_images)[0])
    opt = torch.optim.SGD(stage_param_groups(net, 2, cfg))
    model = wrap(net, di)
    train_step(model, net, opt, batch, 2, cfg, 100, di.device)
    out.append({k: v.detach().clone() for k, v in net.state_dict().items()})
    return out


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        per = GLOBAL_PAIRS // world
        states = _two_stage_steps(DistInfo(rank, world), slice(rank * per, (rank + 1) * per))
        torch.save(states, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_ddp_step_equals_single_process_step(tmp_path: Path) -> None:
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    single = _two_stage_steps(DistInfo(), slice(0, GLOBAL_PAIRS))
    initial = build_model(tiny_config().model, torch.tensor([20.0, 20.0, 0.0]), torch.tensor([10.0, 10.0, 1.0]),
                          seed=0).state_dict()
    for rank in (0, 1):
        got = torch.load(tmp_path / f"rank{rank}.pt", weights_only=True)
        for stage, (g, s) in enumerate(zip(got, single, strict=True), start=1):
            for name in s:
                a, b = g[name].double(), s[name].double()
                assert torch.equal(torch.isfinite(a), torch.isfinite(b)) and torch.equal(a[~a.isfinite()],
                                                                                         b[~b.isfinite()]), name
                diff = float((a - b)[a.isfinite()].abs().max()) if a.isfinite().any() else 0.0
                assert diff <= 1e-5, f"rank {rank} stage {stage}: {name} differs by {diff:.2e} from one process"
    # and the step really moved the parameters (else equality would be vacuous)
    moved = max(float((single[0][n].double() - initial[n].double()).abs().max()) for n in initial
                if n.startswith("backbone") and initial[n].is_floating_point())
    assert moved > 1e-4, f"stage 1 moved the backbone by only {moved:.2e}"
    moved_gp = max(float((single[1][n].double() - single[0][n].double()).abs().max()) for n in initial
                   if n.startswith("gp.") and "constraint" not in n)
    assert moved_gp > 1e-4, f"stage 2 moved the GP by only {moved_gp:.2e}"
