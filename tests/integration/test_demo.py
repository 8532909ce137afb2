"""`hyloc demo` end to end on the tiny world, as a user runs it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.procs import REPO

pytestmark = pytest.mark.integration


def test_demo_runs_on_the_tiny_world(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--preset", "tiny", "--out", str(out),
                        "--duration", "4"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    text = r.stdout
    assert "not built yet" in text  # bev, gp and evaluate are later issues, and the demo says so
    assert "mcl: done:" in text and "recorder: done:" in text and "dropped 0" in text
    assert "System 2 against ground truth:" in text
    for f in ("nclt/sim_map.png", "ndt_map.npz", "ndt_map.png", "demo.mcap", "localisation.png",
              "effective_config.json"):
        assert (out / f).is_file(), f
