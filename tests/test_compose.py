"""compose.yaml stays valid and names only commands that exist."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from services.cli import available

REPO = Path(__file__).resolve().parents[1]


def test_compose_file_validates() -> None:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (v1) not installed; scripts/setup.sh installs it when run as root")
    r = subprocess.run([exe, "-f", str(REPO / "compose.yaml"), "config", "-q"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr


def test_compose_services_run_existing_commands() -> None:
    # every hyloc service line is `command: ["<hyloc command>", ...]`; zenohd's starts with a flag
    commands = re.findall(r'^\s+command: \["([^"]+)"', (REPO / "compose.yaml").read_text(), re.M)
    hyloc_commands = [c for c in commands if not c.startswith("-")]
    assert len(hyloc_commands) >= 3
    missing = sorted(set(hyloc_commands) - set(available()))
    assert not missing, f"compose.yaml runs commands hyloc does not have: {missing}"
