"""Logging set-up shared by every command: one format, level from --log-level or HYLOC_LOG."""

from __future__ import annotations

import logging
import os
import sys


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler on whatever sys.stderr is when a record is written, not when the handler was made: a
    process that calls several commands' main() (the tests, an embedding tool) swaps sys.stderr between them,
    and a handler holding the first one writes to a closed stream ("I/O operation on closed file")."""

    @property
    def stream(self) -> object:
        return sys.stderr

    @stream.setter
    def stream(self, _value: object) -> None:
        pass  # StreamHandler.__init__ and setStream assign it: the current sys.stderr always wins


def setup_logging(level: str | None = None) -> None:
    """Configure the root logger once: `time level name: message` on stderr."""
    lvl = (level or os.environ.get("HYLOC_LOG", "INFO")).upper()
    root = logging.getLogger()
    if getattr(root, "_hyloc_configured", False):
        root.setLevel(lvl)
        return
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
    root.handlers[:] = [handler]
    root.setLevel(lvl)
    root._hyloc_configured = True  # type: ignore[attr-defined]


def get_logger(name: str) -> logging.Logger:
    return logging.getLogger(f"hyloc.{name}")
