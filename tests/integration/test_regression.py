"""Regression: the committed recording's inputs, replayed through a fresh `hyloc mcl`, give the
recorded poses (DESIGN §6). Regenerate with `python -m tests.support.make_regression` after an
intentional change of the filter."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from common.geometry import rotation_angle
from common.messages import PoseEstimate
from common.recording import read_recording
from tests.mcl_fixtures import TinySim, make_tiny_sim
from tests.support.make_regression import OUT, SIDECAR
from tests.support.procs import free_port, hyloc, router

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


def test_replayed_recording_gives_the_recorded_poses(tiny: TinySim, tmp_path: Path) -> None:
    meta = json.loads(SIDECAR.read_text())
    recorded = [PoseEstimate.decode(m.payload) for m in read_recording(OUT) if m.key.endswith("/mcl/pose")]
    n_scans = sum(1 for m in read_recording(OUT) if m.key.endswith("/lidar/points"))
    assert len(recorded) == n_scans > 10
    port = free_port()
    r = router(port)
    out = tmp_path / "again.mcap"
    rec = hyloc("record", "-o", str(out), "--keys", "hyloc/*/mcl/pose", port=port)
    mcl = hyloc("mcl", "--map", str(tiny.map_path), "--init", "pose", "--seed", str(meta["rng_seed"]),
                "--pose", ",".join(repr(v) for v in meta["pose"]), port=port)
    try:
        rec.wait_for("recorder: recording")
        mcl.wait_for("mcl: init", timeout=120)
        rep = hyloc("replay", "mcap", str(OUT), "--topics", "hyloc/*/lidar/points", "hyloc/*/odom",
                    "--lockstep", "--no-progress", port=port)
        assert rep.wait(300) == 0, rep.output()
        time.sleep(0.3)
        assert mcl.stop(signal.SIGINT) == 0
        assert rec.stop(signal.SIGINT) == 0
    finally:
        mcl.kill()
        rec.kill()
        r.stop()
    again = {p.source_stamp_ns: p for p in (PoseEstimate.decode(m.payload) for m in read_recording(out))}
    assert sorted(again) == sorted(p.source_stamp_ns for p in recorded)
    for p in recorded:
        q = again[p.source_stamp_ns]
        assert q.status == p.status
        assert (p.T_map_base is None) == (q.T_map_base is None)
        if p.T_map_base is not None and q.T_map_base is not None:
            a, b = p.T_map_base.matrix(), q.T_map_base.matrix()
            assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 1e-3
            assert np.degrees(rotation_angle(a[:3, :3], b[:3, :3])) < 0.01
