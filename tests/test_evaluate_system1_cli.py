"""`hyloc evaluate system1` end to end on a small handmade NCLT root: table1.json, table1.md, PNGs; the frames
it scores are the BEVs the online pipeline (BevAccumulator -> SeedPredictor) would see; another world's model
is refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from common.geometry import Pose
from common.messages import BevImage
from common.nclt import NcltSession
from common.splits import load_split, world_id
from services.bev.core import BevAccumulator
from services.evaluate.__main__ import main as evaluate_main
from services.gp.serve import SeedPredictor
from services.gp.train import load_model
from tests.support.handmade_nclt import write_session
from tests.test_gp_serve import created_model
from tests.test_gp_synth import BEV

torch.set_num_threads(1)
TEST = ["2012-02-12", "2012-04-29"]


@pytest.fixture(scope="module")
def root_and_split(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("eval_s1")
    root = base / "handmade"
    for i, d in enumerate(TEST):
        write_session(root, d, n_scans=12, seed=i)
    split = base / "split.json"
    split.write_text(json.dumps({"name": "handmade", "train": ["2012-01-08"], "test": TEST}))
    return root, split


def online_errors(root: Path, model: Path, turned_choice: bool = False) -> list[float]:
    """What the services would compute, scan by scan: the BEV node's window, the gp node's seed; the error of
    each seed's position against ground truth."""
    net, meta = load_model(model)
    sp = SeedPredictor(net, meta, str(model), turned_choice=turned_choice)
    out = []
    for d in TEST:
        s = NcltSession.open(root, d)
        acc = BevAccumulator(BEV)
        for i in range(len(s)):
            res = acc.update(int(s.stamps_ns[i]), s.scan(i).points_base, s.T_odom_base[i])
            msg = BevImage(stamp_ns=res.source_stamp_ns, image=res.image, resolution_m=BEV.resolution_m,
                           size_m=BEV.size_m, z_min_m=BEV.z_min_m, z_max_m=BEV.z_max_m, n_scans=res.n_scans,
                           source_stamp_ns=res.source_stamp_ns)
            f = sp.predict_bev(msg)
            out.append(float(np.linalg.norm(f.position - Pose.from_matrix(s.T_map_base[i]).position)))
    return out


def table1_of_untrained_model(root: Path, split: Path, tmp_path: Path, seed: int,
                              *flags: str) -> tuple[Path, Path, dict]:
    """`hyloc evaluate system1` of an untrained model of the handmade world: (model, out folder, table1.json)."""
    images = np.random.default_rng(seed).integers(0, 255, (64, BEV.pixels, BEV.pixels), dtype=np.uint8)
    model = created_model(tmp_path / "m.pt", world_id(root, load_split(split)), BEV, images)
    out = tmp_path / "eval"
    assert evaluate_main(["system1", "--data", str(root), "--split", str(split), "--model", str(model), "-o",
                          str(out), "--no-progress", "--cache", str(tmp_path / "cache"), *flags]) == 0
    return model, out, json.loads((out / "table1.json").read_text())


def test_table1_of_a_model_on_the_test_sessions(root_and_split: tuple[Path, Path], tmp_path: Path) -> None:
    root, split = root_and_split
    world = world_id(root, load_split(split))
    model, out, doc = table1_of_untrained_model(root, split, tmp_path, 0)
    assert sorted(doc["sessions"]) == TEST
    n = {d: len(NcltSession.open(root, d)) for d in TEST}
    assert {d: doc["sessions"][d]["frames"] for d in TEST} == n and doc["overall"]["frames"] == sum(n.values())
    assert doc["config"]["world_id"] == world and len(doc["bins"]) == 11
    assert sum(b["frames"] for b in doc["bins"]) == sum(n.values())
    # the evaluation scores exactly what the online pipeline would publish
    online = online_errors(root, model)
    assert doc["overall"]["median_trans_m"] == pytest.approx(float(np.median(online)), abs=1e-4)
    assert doc["overall"]["mean_trans_m"] == pytest.approx(float(np.mean(online)), abs=1e-4)
    md = (out / "table1.md").read_text()
    assert "| overall |" in md and "paper (NCLT)" in md
    for png in ("system1_error_cdf.png", "system1_uncertainty.png"):
        assert (out / png).stat().st_size > 10_000


def test_the_turned_choice_scores_what_gp_serve_turned_choice_publishes(root_and_split: tuple[Path, Path],
                                                                       tmp_path: Path) -> None:
    root, split = root_and_split
    model, _, doc = table1_of_untrained_model(root, split, tmp_path, 1, "--turned-choice")
    online = online_errors(root, model, turned_choice=True)
    assert doc["overall"]["mean_trans_m"] == pytest.approx(float(np.mean(online)), abs=1e-4)
    assert doc["config"]["evaluate"]["turned_choice"] is True
    t = doc["turned_choice"]
    assert 0 <= t["frames_turned"] <= doc["overall"]["frames"] and t["share_turned"] == pytest.approx(
        t["frames_turned"] / doc["overall"]["frames"])


def test_a_model_with_a_place_bank_reports_recall_at_1_and_k(root_and_split: tuple[Path, Path],
                                                             tmp_path: Path) -> None:
    """With a place bank (here of the test sessions' own frames, so retrieval is easy), table1.json gains the
    multimodal figures, computed as `gp serve --multimodal` would publish them scan by scan."""
    from services.gp.dataset import build_frames
    from services.gp.multimodal import MultimodalConfig, add_place_bank, build_place_bank, load_place_bank

    root, split = root_and_split
    world = world_id(root, load_split(split))
    images = np.random.default_rng(0).integers(0, 255, (64, BEV.pixels, BEV.pixels), dtype=np.uint8)
    model = created_model(tmp_path / "m.pt", world, BEV, images)
    net, meta = load_model(model)
    frames = build_frames(root, TEST, BEV, world, 1, tmp_path / "cache")
    add_place_bank(model, build_place_bank(net, frames, int(meta["config"]["crop_px"]), BEV.resolution_m,
                                           stride_m=0.5), {"stride_m": 0.5})
    out = tmp_path / "eval"
    assert evaluate_main(["system1", "--data", str(root), "--split", str(split), "--model", str(model), "-o",
                          str(out), "--no-progress", "--cache", str(tmp_path / "cache")]) == 0
    mm = json.loads((out / "table1.json").read_text())["multimodal"]
    assert mm["k"] == 5 and sorted(mm["sessions"]) == TEST and mm["overall"]["frames"] == len(frames)
    assert 0 <= mm["overall"]["recall_at_1"] <= mm["overall"]["recall_at_k"] <= 1
    # the online pipeline's seeds, scan by scan, give the same recall@K
    net, meta = load_model(model)
    sp = SeedPredictor(net, meta, str(model), multimodal=MultimodalConfig(),
                       bank=load_place_bank(model, net.cfg.feature_dim))
    hits_k, hits_1, n = 0, 0, 0
    for d in TEST:
        s = NcltSession.open(root, d)
        acc = BevAccumulator(BEV)
        for i in range(len(s)):
            res = acc.update(int(s.stamps_ns[i]), s.scan(i).points_base, s.T_odom_base[i])
            f = sp.predict(res.image, resolution_m=BEV.resolution_m, size_m=BEV.size_m, z_min_m=BEV.z_min_m,
                           z_max_m=BEV.z_max_m, source_stamp_ns=res.source_stamp_ns)
            e = [float(np.linalg.norm(c.position - s.T_map_base[i, :3, 3])) for c in f.components]
            hits_1 += e[0] < 5.0
            hits_k += min(e) < 5.0
            n += 1
    assert mm["overall"]["recall_at_k"] == pytest.approx(hits_k / n, abs=1e-9)
    assert mm["overall"]["recall_at_1"] == pytest.approx(hits_1 / n, abs=1e-9)
    assert "recall@5" in (out / "table1.md").read_text()


def test_a_model_of_another_world_is_refused(root_and_split: tuple[Path, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    root, split = root_and_split
    images = np.zeros((8, BEV.pixels, BEV.pixels), np.uint8)
    model = created_model(tmp_path / "other.pt", "elsewhere:0123456789abcdef", BEV, images)
    assert evaluate_main(["system1", "--data", str(root), "--split", str(split), "--model", str(model), "-o",
                          str(tmp_path / "eval"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "elsewhere:0123456789abcdef" in err[0] and "another dataset or split" in err[0]
