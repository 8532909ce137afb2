"""GP checkpoints: identical predictions after a round trip, weights_only loading, tamper/truncation refused."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common.errors import ModelError
from common.gp_checkpoint import load_checkpoint, save_checkpoint
from services.gp.train import KIND, build_model, load_model, run_meta
from tests.test_gp_synth import tiny_config

torch.set_num_threads(1)


def _stage2_model(tmp_path: Path) -> tuple[Any, Path]:
    cfg = tiny_config()
    net = build_model(cfg.model, torch.tensor([50.0, 60.0, 0.5]), torch.tensor([20.0, 10.0, 1.0]), seed=3)
    net.stage = 2
    feats = net.features(torch.randint(0, 255, (40, 1, 32, 32), dtype=torch.uint8))[0].detach()
    net.init_gp(feats)
    with torch.no_grad():  # move every parameter off its initial value so a wrong load would show
        for p in net.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path / "model.pt"
    save_checkpoint(path, run_meta(cfg, {"world_id": "synth:0"}, net, 2, 1, True, []),
                    {"model": net.state_dict(), "torch_rng": torch.get_rng_state()})
    return net, path


def test_round_trip_gives_identical_predictions(tmp_path: Path) -> None:
    net, path = _stage2_model(tmp_path)
    images = torch.randint(0, 255, (6, 1, 32, 32), dtype=torch.uint8)
    a = net.predict(images)
    loaded, meta = load_model(path)
    b = loaded.predict(images)
    assert meta["kind"] == KIND and meta["world_id"] == "synth:0" and loaded.stage == 2
    assert a.variance is not None and b.variance is not None
    assert torch.equal(a.position, b.position), "positions differ after the round trip"
    assert torch.equal(a.variance, b.variance), "variances differ after the round trip"
    assert torch.equal(a.quaternion, b.quaternion)
    assert float(a.variance.min()) > 0


def test_nested_state_survives(tmp_path: Path) -> None:
    """Optimiser state (int keys, tuples, None, tensors) comes back as it went in."""
    p = torch.nn.Parameter(torch.randn(3))
    opt = torch.optim.Adam([p], lr=1e-3)
    p.grad = torch.ones(3)
    opt.step()
    save_checkpoint(tmp_path / "c.pt", {"x": 1}, {"optimizer": opt.state_dict()})
    meta, state = load_checkpoint(tmp_path / "c.pt")
    opt2 = torch.optim.Adam([torch.nn.Parameter(p.detach().clone())], lr=1e-3)
    opt2.load_state_dict(state["optimizer"])
    assert meta == {"x": 1}
    s1, s2 = opt.state_dict()["state"][0], opt2.state_dict()["state"][0]
    assert torch.equal(s1["exp_avg"], s2["exp_avg"]) and torch.equal(s1["step"], s2["step"])


def test_loading_uses_weights_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _, path = _stage2_model(tmp_path)
    seen: list[Any] = []
    real = torch.load

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(kwargs.get("weights_only"))
        return real(*args, **kwargs)

    monkeypatch.setattr(torch, "load", spy)
    load_model(path)
    assert seen == [True]


class _Evil:
    def __reduce__(self) -> tuple[Any, ...]:
        return (print, ("code ran while loading",))


def test_pickled_code_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    torch.save({"format": "hyloc.gp.checkpoint/1", "tensors": {}, "meta_json": "{}", "sha256": "", "x": _Evil()},
               path, pickle_protocol=pickle.DEFAULT_PROTOCOL)
    with pytest.raises(ModelError, match=r"evil\.pt"):
        load_checkpoint(path)


def test_tampered_file_is_refused(tmp_path: Path) -> None:
    _, path = _stage2_model(tmp_path)
    raw = torch.load(path, weights_only=True)
    name = sorted(raw["tensors"])[0]
    raw["tensors"][name] = raw["tensors"][name].clone()
    raw["tensors"][name].view(-1)[0] += 1e-3
    torch.save(raw, path)
    with pytest.raises(ModelError, match=r"model\.pt: SHA-256 mismatch \(expected [0-9a-f]{64}.*found [0-9a-f]{64}"):
        load_model(path)


def test_tampered_metadata_is_refused(tmp_path: Path) -> None:
    _, path = _stage2_model(tmp_path)
    raw = torch.load(path, weights_only=True)
    raw["meta_json"] = raw["meta_json"].replace("synth:0", "synth:1")
    torch.save(raw, path)
    with pytest.raises(ModelError, match="SHA-256 mismatch"):
        load_model(path)


def test_flipped_byte_on_disk_is_refused(tmp_path: Path) -> None:
    _, path = _stage2_model(tmp_path)
    data = bytearray(path.read_bytes())
    # flip a byte in the middle: inside the tensor storage, or a zip record (then torch.load fails)
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ModelError, match=r"model\.pt"):
        load_model(path)


@pytest.mark.parametrize("keep", [0.0, 0.5, 0.99])
def test_truncated_file_is_refused(tmp_path: Path, keep: float) -> None:
    _, path = _stage2_model(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ModelError, match=r"model\.pt: not a readable GP checkpoint"):
        load_model(path)


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"nope\.pt: GP model file not found"):
        load_model(tmp_path / "nope.pt")


def test_not_a_gp_checkpoint(tmp_path: Path) -> None:
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match=r"other\.pt: expected checkpoint format hyloc\.gp\.checkpoint/1"):
        load_checkpoint(tmp_path / "other.pt")
    assert np.isfinite(0.0)


def test_fast_inference_equals_gpytorch(tmp_path: Path) -> None:
    """`predict` (cached whitened-SVGP algebra) agrees with gpytorch's own predictive path."""
    net, _ = _stage2_model(tmp_path)
    net.eval()
    images = torch.randint(0, 255, (9, 1, 32, 32), dtype=torch.uint8)
    a, b = net.predict(images, exact=True), net.predict(images)
    assert a.variance is not None and b.variance is not None
    assert a.latent_variance is not None and b.latent_variance is not None
    assert float((a.position - b.position).abs().max()) < 1e-4
    assert float(((a.variance - b.variance) / a.variance).abs().max()) < 1e-3
    assert float(((a.latent_variance - b.latent_variance) / a.latent_variance).abs().max()) < 1e-3
    with torch.no_grad():  # a changed parameter invalidates the cache
        net.gp.variational_strategy.base_variational_strategy._variational_distribution.variational_mean.add_(0.5)
    c, d = net.predict(images, exact=True), net.predict(images)
    assert float((c.position - a.position).abs().max()) > 1e-2
    assert float((c.position - d.position).abs().max()) < 1e-4
