"""Training System 1 on a tiny seeded synthetic route: bounded error on held-out frames, informative
variance, and `--resume` giving the same parameters as an uninterrupted run."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common.gp_checkpoint import load_checkpoint
from services.gp.dataset import FrameSet, split_train_val
from services.gp.model import PoseNet
from services.gp.train import load_model, pose_errors, predict_frames, train
from tests.test_gp_synth import frames_at, pose, route_poses, tiny_config, world_points

torch.set_num_threads(1)

WORLD_M = 200.0
#: the route: a loop around (60, 60); the far poses lie >= 60 m from it, so their BEVs (40 m wide)
#: share no structure with any training BEV
FAR_XY = [(160.0, 160.0), (170.0, 40.0), (40.0, 170.0), (150.0, 100.0), (100.0, 160.0), (180.0, 180.0)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[PoseNet, FrameSet, Any, Path]:
    world = world_points(0, WORLD_M)
    frames = frames_at(world, route_poses(360))
    cfg = tiny_config(max_rotation_deg=0.0)
    out = tmp_path_factory.mktemp("gp") / "model.pt"
    net = train(frames, cfg, out, {"world_id": "synth:0"}, progress=False)
    return net, frames, world, out


def test_bounded_error_on_held_out_route_frames(trained: tuple[PoseNet, FrameSet, Any, Path]) -> None:
    net, frames, _, out = trained
    cfg = tiny_config()
    train_idx, val_idx = split_train_val(frames, cfg.val_every)
    pred = predict_frames(net, frames, val_idx, cfg.crop_px)
    et, er = pose_errors(pred, frames.T_map_base[val_idx])
    # what knowing nothing costs: always answering the mean training position
    p = frames.T_map_base[:, :3, 3]
    blind = np.linalg.norm(p[val_idx] - p[train_idx].mean(0), axis=1)
    msg = (f"held-out frames: median {np.median(et):.2f} m, max {et.max():.2f} m, median {np.median(er):.1f} deg "
           f"(the mean position: median {np.median(blind):.1f} m)")
    assert np.median(et) < 3.5 and et.max() < 10.0, msg
    assert np.median(er) < 12.0, msg
    assert np.median(blind) > 15.0, msg
    meta, _ = load_checkpoint(out)
    assert meta["complete"] and meta["stage"] == 2 and len(meta["history"]) == cfg.stage1.epochs + cfg.stage2.epochs
    assert meta["history"][-1]["val_median_m"] == pytest.approx(float(np.median(et)), rel=1e-5)


def test_variance_is_larger_far_from_training_poses(trained: tuple[PoseNet, FrameSet, Any, Path]) -> None:
    """The GP's latent variance (its uncertainty about the mean) is larger on frames >= 60 m from the route
    than on held-out route frames (measured: median 2.3 vs 3.8 m^2, 1.6x; the far minimum 2.6 is under the
    near p90 2.8, so the bound is on medians); the predictive variance (latent + the learned per-axis noise,
    ~13 m^2 here: the seed's covariance) is larger there too (15.5 vs 16.9 m^2)."""
    net, frames, world, _ = trained
    cfg = tiny_config()
    _, val_idx = split_train_val(frames, cfg.val_every)
    near = predict_frames(net, frames, val_idx, cfg.crop_px)
    rng = np.random.default_rng(7)
    far_T = np.stack([pose(x, y, float(rng.uniform(-math.pi, math.pi))) for x, y in FAR_XY])
    far = predict_frames(net, frames_at(world, far_T), np.arange(len(far_T)), cfg.crop_px)
    assert near.latent_variance is not None and far.latent_variance is not None
    assert near.variance is not None and far.variance is not None

    def mag(v: torch.Tensor) -> np.ndarray:  # Fig. 4's magnitude: the L2 norm of the per-axis variances
        out: np.ndarray = torch.linalg.vector_norm(v, dim=1).numpy()
        return out

    ln, lf = mag(near.latent_variance), mag(far.latent_variance)
    pn, pf = mag(near.variance), mag(far.variance)
    msg = (f"latent variance magnitude (m^2): near the route median {np.median(ln):.2f} "
           f"(p90 {np.percentile(ln, 90):.2f}), far from it median {np.median(lf):.2f} (min {lf.min():.2f}); "
           f"predictive: near median {np.median(pn):.2f}, far median {np.median(pf):.2f}")
    assert np.median(lf) > 1.5 * np.median(ln), msg
    assert np.median(pf) > np.median(pn), msg
    assert np.all(pn >= ln) and np.all(pf >= lf), "predictive variance below the latent one"


def test_resume_equals_uninterrupted(tmp_path: Path) -> None:
    """2 epochs straight == 1 epoch, interrupted, then resume for the rest (bit-identical parameters)."""
    world = world_points(3, 120.0)
    frames = frames_at(world, route_poses(80))
    cfg = tiny_config(stage1={"epochs": 1, "lr": 3e-3}, stage2={"epochs": 1, "lr": 1e-2}, batch_size=8)
    straight = train(frames, cfg, tmp_path / "a.pt", {"world_id": "synth:3"}, progress=False)
    train(frames, cfg, tmp_path / "b.pt", {"world_id": "synth:3"}, progress=False, stop_after_epochs=1)
    meta, state = load_checkpoint(tmp_path / "b.pt")
    assert (meta["stage"], meta["epoch"], meta["complete"]) == (1, 1, False)
    saved_np = state["numpy_rng"]["keys"].numpy()
    np.random.seed(12345)  # a fresh process: other RNG states than the interrupted one's
    torch.manual_seed(12345)
    resumed = train(frames, cfg, tmp_path / "b.pt", {"world_id": "synth:3"}, resume=True, progress=False)
    np_state = np.random.get_state(legacy=True)
    assert isinstance(np_state, tuple) and np.array_equal(np_state[1].astype(np.int64), saved_np)
    a, b = straight.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs between the straight and the resumed run"
    la, _ = load_model(tmp_path / "a.pt")
    lb, _ = load_model(tmp_path / "b.pt")
    img = torch.from_numpy(frames.images[:4, 4:36, 4:36].copy())[:, None]
    assert torch.equal(la.predict(img).position, lb.predict(img).position)
