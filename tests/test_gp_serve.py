"""Serving System 1 (services.gp.serve, services.gp.node's checks): a BEV becomes the seed the model
predicts for it, its covariance the GP's per-axis variances; BEVs of another geometry, models of another
world, stage-1 and corrupt models are refused. The model is a tiny one trained here for a few epochs on
the synthetic route of tests/test_gp_synth.py."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common.errors import ModelError
from common.gp_checkpoint import save_checkpoint
from common.messages import BevImage, PoseSeed
from common.ndt_map import NdtMap, NdtMapConfig
from services.bev.config import BevConfig
from services.gp.__main__ import main as gp_main
from services.gp.dataset import FrameSet
from services.gp.model import PoseNet
from services.gp.node import load_predictor
from services.gp.serve import ORIENTATION_VAR_RAD2, GpServeConfig, SeedPredictor, model_input
from services.gp.train import build_model, load_model, predict_frames, run_meta, train
from services.map.core import NdtMapBuilder
from tests.test_gp_synth import BEV, frames_at, route_poses, tiny_config, world_points

torch.set_num_threads(1)
WORLD = "synth:serve"


def model_meta(world_id: str, bev: BevConfig) -> dict[str, Any]:
    """What `hyloc gp train` stores beside the weights that serving reads: the world and the BEV geometry."""
    return {"world_id": world_id, "bev_config": json.loads(bev.model_dump_json())}


def created_model(path: Path, world_id: str, bev: BevConfig, images: np.ndarray, seed: int = 0) -> Path:
    """An untrained stage-2 tiny model (the GP started at the features of `images` (N, S, S) u8), saved as a
    checkpoint: seconds to make, for tests that need a model of a given world and geometry, not a good one."""
    cfg = tiny_config()
    net = build_model(cfg.model, torch.tensor([10.0, -5.0, 0.0]), torch.tensor([20.0, 10.0, 1.0]), seed)
    net.stage = 2
    net.init_gp(net.features(model_input(images, cfg.crop_px))[0].detach())
    save_checkpoint(path, run_meta(cfg, model_meta(world_id, bev), net, 2, 1, True, []),
                    {"model": net.state_dict(), "torch_rng": torch.get_rng_state()})
    return path


def train_tiny(out: Path) -> tuple[PoseNet, dict[str, Any], FrameSet, Path]:
    """A tiny model trained 3 + 2 epochs on 90 frames of the synthetic route (a few seconds), saved to `out`
    and loaded back: (net, meta, frames, out)."""
    frames = frames_at(world_points(0, 200.0), route_poses(90))
    cfg = tiny_config(max_rotation_deg=0.0, stage1={"epochs": 3, "lr": 3e-3}, stage2={"epochs": 2, "lr": 2e-2})
    train(frames, cfg, out, model_meta(WORLD, BEV), progress=False)
    net, meta = load_model(out)
    return net, meta, frames, out


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[PoseNet, dict[str, Any], FrameSet, Path]:
    return train_tiny(tmp_path_factory.mktemp("gp_serve") / "tiny.pt")


def bev_of(image: np.ndarray, stamp_ns: int, cfg: BevConfig = BEV) -> BevImage:
    return BevImage(stamp_ns=stamp_ns, image=image, resolution_m=cfg.resolution_m, size_m=cfg.size_m,
                    z_min_m=cfg.z_min_m, z_max_m=cfg.z_max_m, n_scans=cfg.k, source_stamp_ns=stamp_ns)


def test_seed_fields_equal_the_models_prediction(trained: tuple[PoseNet, dict[str, Any], FrameSet, Path]) -> None:
    """BEV -> seed one at a time equals the evaluation's batched predict_frames on the same frames; the
    covariance is diag(GP variances); the seed survives the wire."""
    net, meta, frames, path = trained
    sp = SeedPredictor(net, meta, str(path))
    assert sp.world_id == WORLD and sp.crop_px == 32 and sp.geometry.pixels == 40 and sp.complete
    idx = np.arange(0, len(frames), 7, dtype=np.int64)
    want = predict_frames(net, frames, idx, sp.crop_px)
    one = predict_frames(net, frames, idx, sp.crop_px, batch=1)  # the serve path's batch: the same kernels
    assert want.variance is not None
    for n, i in enumerate(idx):
        stamp = int(frames.stamps_ns[i]) + 1
        f = sp.predict_bev(bev_of(frames.images[i], stamp))
        assert f.source_stamp_ns == stamp and f.world_id == WORLD
        # the same BEV through the message, the crop and the network as the evaluation's frames: bit for bit
        # at the same batch size
        np.testing.assert_allclose(f.position, one.position[n].double().numpy(), rtol=0, atol=1e-9)
        # float32 convolutions at batch 1 and batch 13 differ in the last bits of the features, and a GP
        # interpolating its training labels (gp_init: labels, a short lengthscale) scales that up: measured
        # 2.7e-5 m on an Intel Xeon, 1.07e-4 m on an AMD EPYC (other kernels). Bound: DESIGN §6's 1 mm for
        # "the same pose"
        np.testing.assert_allclose(f.position, want.position[n].double().numpy(), rtol=0, atol=1e-3)
        var = want.variance[n].double().numpy()
        np.testing.assert_allclose(np.diag(f.position_cov), var, rtol=1e-5, atol=1e-9)
        assert np.count_nonzero(f.position_cov - np.diag(np.diag(f.position_cov))) == 0 and var.min() > 0
        np.testing.assert_allclose(f.quaternion, want.quaternion[n].double().numpy(), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(f.orientation_cov, np.diag(ORIENTATION_VAR_RAD2))
        m = PoseSeed.decode(f.message(latency_ms=2.5).encode())
        assert (m.stamp_ns, m.source_stamp_ns, m.world_id, m.latency_ms) == (stamp, stamp, WORLD, 2.5)
        for name in ("position", "position_cov", "quaternion", "orientation_cov"):
            np.testing.assert_array_equal(getattr(m, name), getattr(f, name))
    # the seeds differ from frame to frame: a real prediction, not a constant
    spread = np.ptp(want.position[:, :2].numpy(), axis=0)
    assert spread.min() > 1.0, f"predicted positions spread only {spread} m over the route"


def test_configured_orientation_variance(trained: tuple[PoseNet, dict[str, Any], FrameSet, Path]) -> None:
    net, meta, frames, _ = trained
    f = SeedPredictor(net, meta, orientation_var_rad2=[0.01, 0.02, 0.3]).predict_bev(bev_of(frames.images[0], 5))
    np.testing.assert_array_equal(f.orientation_cov, np.diag([0.01, 0.02, 0.3]))
    with pytest.raises(ModelError, match=r"3 positive numbers.*found \[0\.1, 0\.0, 0\.3\]"):
        SeedPredictor(net, meta, orientation_var_rad2=[0.1, 0.0, 0.3])


@pytest.mark.parametrize(("change", "found"), [
    ({"resolution_m": 0.5, "size_m": 20.0}, r"found shape \(40, 40\), 0\.5 m/px \(20 m\)"),
    ({"size_m": 80.0, "resolution_m": 2.0}, r"found shape \(40, 40\), 2 m/px \(80 m\)"),
    ({"z_max_m": 10.0}, r"found shape \(40, 40\), 1 m/px \(40 m\), z -1\.\.10 m"),
    ({"shape": (48, 48)}, r"found shape \(48, 48\)"),
])
def test_a_bev_of_another_geometry_is_refused(trained: tuple[PoseNet, dict[str, Any], FrameSet, Path],
                                              change: dict[str, Any], found: str) -> None:
    net, meta, frames, path = trained
    sp = SeedPredictor(net, meta, str(path))
    geo = {"resolution_m": BEV.resolution_m, "size_m": BEV.size_m, "z_min_m": BEV.z_min_m, "z_max_m": BEV.z_max_m}
    shape = change.pop("shape", (40, 40))
    image = np.zeros(shape, np.uint8)
    image[: min(shape[0], 40), : min(shape[1], 40)] = frames.images[0][: shape[0], : shape[1]]
    with pytest.raises(ModelError, match=r"BEV of scan 7: expected the model's BEV geometry 40x40 px at 1 m/px "
                                         r"\(40 m\), z -1\.\.7 m \(.*tiny\.pt\), " + found):
        sp.predict(image, source_stamp_ns=7, **{**geo, **change})
    sp.predict(frames.images[0], source_stamp_ns=7, **geo)  # the model's own geometry is served


def map_of_world(world_id: str, path: Path) -> Path:
    rng = np.random.default_rng(0)
    b = NdtMapBuilder(NdtMapConfig(resolutions=[2.0], min_range=0.0, min_travel_m=0.0))
    b.add_scan((rng.normal(size=(3000, 3)) * [10, 10, 1]).astype(np.float32), np.eye(4))
    b.add_explored(np.zeros((1, 3)))
    b.finish(world_id).save(path)
    return path


def test_a_model_of_another_world_is_refused(trained: tuple[PoseNet, dict[str, Any], FrameSet, Path],
                                             tmp_path: Path) -> None:
    _, _, _, path = trained
    other = map_of_world("campus:0123456789abcdef", tmp_path / "other.npz")
    with pytest.raises(ModelError, match=rf"tiny\.pt: model of world 'synth:serve', but map {other} is of world "
                                         r"'campus:0123456789abcdef'"):
        load_predictor(GpServeConfig(model=str(path), map=str(other)))
    same = map_of_world(WORLD, tmp_path / "same.npz")
    assert load_predictor(GpServeConfig(model=str(path), map=str(same))).world_id == NdtMap.load(same).world_id


def test_the_command_refuses_at_start_with_one_line(trained: tuple[PoseNet, dict[str, Any], FrameSet, Path],
                                                    tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Another world, a corrupt file, a stage-1 model: exit 1 and one line naming the file, before any bus."""
    _, _, _, path = trained
    other = map_of_world("campus:0123456789abcdef", tmp_path / "other.npz")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    cfg = tiny_config()
    stage1 = tmp_path / "stage1.pt"
    net = build_model(cfg.model, torch.zeros(3), torch.ones(3), 0)
    save_checkpoint(stage1, run_meta(cfg, model_meta(WORLD, BEV), net, 1, 1, False, []), {"model": net.state_dict()})
    cases = [(["--model", str(path), "--map", str(other)], "model of world 'synth:serve', but map"),
             (["--model", str(broken)], "broken.pt: not a readable GP checkpoint"),
             (["--model", str(stage1)], "stage1.pt: expected a stage-2 model"),
             ([], "--model MODEL is required")]
    for args, text in cases:
        assert gp_main(["serve", *args, "--connect", "tcp/127.0.0.1:9"]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("hyloc: error: ") and text in err and "\n" not in err, err


def test_dump_config_covers_every_flag_and_the_bus(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert gp_main(["serve", "--model", "m.pt", "--map", "x.npz", "--threads", "2", "--queue", "5",
                    "--connect", "tcp/127.0.0.1:7999", "--dump-config"]) == 0
    dumped = json.loads(capsys.readouterr().out)
    assert dumped["model"] == "m.pt" and dumped["map"] == "x.npz" and dumped["threads"] == 2 and dumped["queue"] == 5
    assert dumped["orientation_var_rad2"] == list(ORIENTATION_VAR_RAD2)
    assert dumped["bus"]["connect"] == ["tcp/127.0.0.1:7999"]
    (tmp_path / "c.json").write_text(json.dumps(dumped))  # what --dump-config prints, --config reads back
    assert gp_main(["serve", "--config", str(tmp_path / "c.json"), "--dump-config"]) == 0
    assert json.loads(capsys.readouterr().out) == dumped


def test_created_model_helper_gives_a_servable_model(tmp_path: Path) -> None:
    """The integration test's quick model: loads, serves its geometry, carries its world."""
    frames = frames_at(world_points(0), route_poses(8))
    path = created_model(tmp_path / "m.pt", "w:1", BEV, frames.images)
    net, meta = load_model(path)
    f = SeedPredictor(net, meta).predict_bev(bev_of(frames.images[3], 11))
    assert f.world_id == "w:1" and np.all(np.diag(f.position_cov) > 0) and abs(np.linalg.norm(f.quaternion) - 1) < 1e-12
