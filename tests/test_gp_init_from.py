"""`hyloc gp train --init-from CKPT` (services.gp.train.init_network_from): a run starts its network at another
checkpoint's weights (fine-tuning under other settings, or a backbone trained on other worlds), the GP head and
the normalisation its own; a checkpoint of another architecture is refused naming the tensor; the source is
recorded in the run's meta and a resume must name the same one. Tiny synthetic route of tests/test_gp_synth.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.errors import ConfigError, ModelError
from services.gp.train import (
    NETWORK_PARTS,
    build_model,
    init_network_from,
    load_model,
    pose_errors,
    predict_frames,
    train,
)
from tests.test_gp_serve import model_meta
from tests.test_gp_synth import BEV, frames_at, route_poses, tiny_config, world_points

torch.set_num_threads(1)
WORLD = "synth:init_from"


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """A tiny model trained 20 stage-1 epochs on 90 route frames, and those frames."""
    frames = frames_at(world_points(0, 200.0), route_poses(90))
    out = tmp_path_factory.mktemp("init_from") / "source.pt"
    cfg = tiny_config(max_rotation_deg=0.0, stage1={"epochs": 20, "lr": 3e-3}, stage2={"epochs": 0, "lr": 2e-2})
    train(frames, cfg, out, model_meta(WORLD, BEV), progress=False)
    return out, frames


def test_the_network_starts_at_the_sources_weights_and_the_gp_head_stays_fresh(source) -> None:
    path, _ = source
    src, _ = load_model(path)
    cfg = tiny_config()
    net = build_model(cfg.model, torch.tensor([1.0, 2.0, 0.0]), torch.tensor([3.0, 4.0, 1.0]), seed=5)
    fresh = {k: v.clone() for k, v in net.state_dict().items()}
    rec = init_network_from(net, path)
    own, theirs = net.state_dict(), src.state_dict()
    copied = [k for k in own if k.startswith(NETWORK_PARTS)]
    assert rec["tensors"] == len(copied) > 10 and rec["world_id"] == WORLD and rec["stage"] == 1
    assert len(rec["file_sha256"]) == 64 and rec["path"] == str(path.resolve())
    assert all(torch.equal(own[k], theirs[k]) for k in copied)
    kept = [k for k in own if not k.startswith(NETWORK_PARTS)]
    assert any(k.startswith("gp.") for k in kept) and "pos_mean" in kept
    assert all(torch.equal(own[k], fresh[k]) for k in kept)  # the GP head and this run's normalisation


def test_a_checkpoint_of_another_architecture_is_refused_naming_the_tensor(source, tmp_path: Path) -> None:
    path, _ = source
    other = tiny_config().model.model_copy(update={"mlp": [48]})
    net = build_model(other, torch.zeros(3), torch.ones(3), seed=0)
    with pytest.raises(ModelError, match=r"source\.pt: --init-from: tensor 'mlp\.0\.weight' expected shape"):
        init_network_from(net, path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match=r"junk\.pt"):
        init_network_from(net, tmp_path / "junk.pt")


def test_a_run_from_the_source_starts_where_it_ended_and_records_it(source, tmp_path: Path) -> None:
    path, frames = source
    src, _ = load_model(path)
    # one epoch at a learning rate too small to move far: each run shows where it started
    cfg = tiny_config(max_rotation_deg=0.0, stage1={"epochs": 1, "lr": 1e-5}, stage2={"epochs": 0, "lr": 2e-2})
    idx = np.arange(0, len(frames), 10, dtype=np.int64)  # the held-out frames (val_every 10)
    base = pose_errors(predict_frames(src, frames, idx, cfg.crop_px), frames.T_map_base[idx])[0]
    tuned = train(frames, cfg, tmp_path / "tuned.pt", model_meta(WORLD, BEV), progress=False, init_from=path)
    scratch = train(frames, cfg, tmp_path / "scratch.pt", model_meta(WORLD, BEV), progress=False)
    err = {name: pose_errors(predict_frames(n, frames, idx, cfg.crop_px), frames.T_map_base[idx])[0]
           for name, n in (("tuned", tuned), ("scratch", scratch))}
    print({k: round(float(np.median(v)), 2) for k, v in {"source": base, **err}.items()})
    # from the source's weights: where the source ended; from scratch: an untrained network's error
    assert abs(np.median(err["tuned"]) - np.median(base)) < 0.1 * np.median(base)
    assert np.median(err["scratch"]) > 1.5 * np.median(base)
    _, meta = load_model(tmp_path / "tuned.pt")
    assert meta["init_from"]["path"] == str(path.resolve()) and meta["init_from"]["epoch"] == 20
    with pytest.raises(ConfigError, match="--init-from None, the checkpoint's run started from"):
        train(frames, cfg, tmp_path / "tuned.pt", model_meta(WORLD, BEV), progress=False, resume=True)
    again = train(frames, cfg, tmp_path / "tuned.pt", model_meta(WORLD, BEV), progress=False, resume=True,
                  init_from=path)  # the same source: a resume (here of a finished run) goes on
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), tuned.state_dict().values(), strict=True))
