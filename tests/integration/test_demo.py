"""`hyloc demo` end to end on the tiny world, as a user runs it."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from common.recording import read_recording
from tests.support.procs import REPO

pytestmark = pytest.mark.integration


def test_demo_runs_on_the_tiny_world(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--preset", "tiny", "--out", str(out),
                        "--duration", "4"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    text = r.stdout
    assert "not built yet" in text  # bev, gp and evaluate are later issues, and the demo says so
    assert "mcl: done:" in text and "System 2 against ground truth:" in text
    # the recorder's summary is true now: it recorded every message it received and dropped none
    rec = re.search(r"recorder: done: messages in (\d+), recorded (\d+), dropped (\d+)", text)
    assert rec is not None, text[-3000:]
    received, recorded, dropped = map(int, rec.groups())
    assert recorded == received > 0 and dropped == 0, rec.group(0)
    for f in ("nclt/sim_map.png", "ndt_map.npz", "ndt_map.png", "demo.mcap", "localisation.png",
              "localisation.json", "effective_config.json"):
        assert (out / f).is_file(), f
    # the localisation itself: every scan got a pose; within 0.75 m early, then `localised` and precise
    fig = json.loads((out / "localisation.json").read_text())
    scans = sum(1 for m in read_recording(out / "demo.mcap") if m.key.endswith("/lidar/points"))
    assert fig["scans"] == scans > 10
    assert fig["first_success_update"] is not None and fig["first_success_update"] <= 15, fig
    assert fig["first_localised_update"] is not None, fig
    assert fig["median_error_after_localised_m"] < 0.2 and fig["max_error_after_localised_m"] < 0.75, fig
    assert fig["statuses"].get("lost", 0) == 0, fig
