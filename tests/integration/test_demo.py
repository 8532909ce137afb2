"""`hyloc demo` end to end on the tiny world (sessions lengthened to 150 scans), as a user runs it: the real
processes, a kidnap during the replay, the recording and the report."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.gp_checkpoint import load_checkpoint
from common.messages import ReplayStatus
from common.ndt_map import NdtMap
from common.recording import read_recording
from services.gp.multimodal import PlaceBank, add_place_bank
from tests.support.procs import REPO
from tests.test_gp_serve import created_model
from tests.test_gp_synth import BEV

pytestmark = pytest.mark.integration

TRAIN = ["2012-01-08", "2012-01-15", "2012-01-22", "2012-02-02", "2012-02-04", "2012-02-05", "2012-03-31",
         "2012-09-28"]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("demo")
    sim_cfg = base / "sim.json"
    sim_cfg.write_text(json.dumps({"route": {"scans_per_session": [150, 150]}, "sessions": [*TRAIN, "2012-02-12"]}))
    return base / "demo", sim_cfg


def run_demo(out: Path, sim_cfg: Path, *args: str) -> str:
    r = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--preset", "tiny", "--out", str(out),
                        "--sim-config", str(sim_cfg), "--duration", "20", "--kidnap", "8:18", *args],
                       cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout


def recorded_counts(mcap: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for m in read_recording(mcap):
        k = m.key.split("/", 2)[2]
        counts[k] = counts.get(k, 0) + 1
    return counts


def test_demo_localises_notices_the_kidnap_and_relocalises(demo_dir: tuple[Path, Path]) -> None:
    """With seeds of ground truth + 10 m noise (the test tool in place of System 1): within 0.75 m early,
    `localised` and precise, the kidnap detected (`lost`) and the filter localised again at the truth."""
    out, sim_cfg = demo_dir
    text = run_demo(out, sim_cfg, "--system1", "ground_truth")
    rec = re.search(r"recorder: done: messages in (\d+), recorded (\d+), dropped (\d+)", text)
    assert rec is not None, text[-3000:]
    received, recorded, dropped = map(int, rec.groups())
    assert recorded == received > 0 and dropped == 0, rec.group(0)  # the recorder's true counters
    for f in ("tiny_world/sim_map.png", "ndt_map.npz", "ndt_map.png", "demo.mcap", "localisation.png",
              "localisation.json", "effective_config.json"):
        assert (out / f).is_file(), f
    fig = json.loads((out / "localisation.json").read_text())
    counts = recorded_counts(out / "demo.mcap")
    assert fig["scans"] == counts["lidar/points"] == counts["mcl/pose"] > 60
    assert fig["first_success_update"] is not None and fig["first_success_update"] <= 30, fig
    assert fig["first_localised_update"] is not None and fig["median_error_after_localised_m"] < 0.2, fig
    assert len(fig["kidnaps"]) == 1, fig["kidnaps"]
    k = fig["kidnaps"][0]
    assert k["updates_to_detect"] is not None and k["updates_to_detect"] <= 10, k
    assert k["updates_to_relocalise"] is not None and k["updates_to_relocalise"] <= 40, k
    assert "kidnap 1: detected after" in text


def test_demo_runs_system1_as_processes(demo_dir: tuple[Path, Path], tmp_path: Path) -> None:
    """The real pipeline: bev and gp serve between the replayer and mcl --init gp, one BEV, one seed and one
    pose per scan, the kidnap announced in replay/status. The demo's own model (here OUT/<world>_gp.pt, with a
    verified place bank) gets the map's places on its first run. (The model is an untrained one of this world:
    the mechanics, not System 1's accuracy, which bench/RESULTS.md measures.)"""
    out, sim_cfg = demo_dir
    if not (out / "ndt_map.npz").is_file():
        run_demo(out, sim_cfg, "--system1", "ground_truth")  # builds the world and map (cached for this run)
    ndt_map = NdtMap.load(out / "ndt_map.npz")
    world = ndt_map.world_id
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (32, BEV.pixels, BEV.pixels), dtype=np.uint8)
    model = created_model(out / f"{world.split(':')[0]}_gp.pt", world, BEV, images)
    where = ndt_map.explored_positions[::20]
    n = len(where)
    add_place_bank(model, PlaceBank(rng.normal(size=(n, 8)).astype(np.float32), where, np.tile([0.0, 0, 0, 1], (n, 1)),
                                    rng.integers(0, 255, (n, 20, 60)).astype(np.uint8), 20.0), {"stride_m": 1.0})
    text = run_demo(out, sim_cfg)
    assert f"[3] System 1 model {model}" in text and "bev -> gp -> mcl" in text
    assert "adding the map's places to it" in text and "map_places" in load_checkpoint(model)[0]
    assert re.search(r"gp serve: model .*and \d+ map places", (out / "logs" / "gp.log").read_text())
    counts = recorded_counts(out / "demo.mcap")
    assert counts["lidar/points"] > 60
    assert counts["bev"] == counts["gp/seed"] == counts["mcl/pose"] == counts["lidar/points"], counts
    assert re.search(r"gp serve: done: .*; (\d+) seeds", text) is not None
    statuses = [ReplayStatus.decode(m.payload) for m in read_recording(out / "demo.mcap")
                if m.key.endswith("/replay/status")]
    assert [e["type"] for e in statuses[-1].events] == ["kidnap"]
