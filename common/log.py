"""Logging set-up shared by every command: one format, level from --log-level or HYLOC_LOG."""

from __future__ import annotations

import logging
import os
import sys


def setup_logging(level: str | None = None) -> None:
    """Configure the root logger once: `time level name: message` on stderr."""
    lvl = (level or os.environ.get("HYLOC_LOG", "INFO")).upper()
    root = logging.getLogger()
    if getattr(root, "_hyloc_configured", False):
        root.setLevel(lvl)
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
    root.handlers[:] = [handler]
    root.setLevel(lvl)
    root._hyloc_configured = True  # type: ignore[attr-defined]


def get_logger(name: str) -> logging.Logger:
    return logging.getLogger(f"hyloc.{name}")
