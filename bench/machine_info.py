"""What every benchmark records about the machine it ran on (bench/RESULTS.md names it)."""

from __future__ import annotations

import importlib.metadata
import os
import platform
from pathlib import Path
from typing import Any


def machine(*packages: str) -> dict[str, Any]:
    """nproc, CPU model, Python, the versions of `packages`, and the load average at the start."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    info: dict[str, Any] = {"nproc": os.cpu_count(), "cpu": model or platform.processor(),
                            "python": platform.python_version(), "loadavg_at_start": load}
    for pkg in packages:
        info[pkg.removeprefix("eclipse-")] = importlib.metadata.version(pkg)
    return info
