"""The error hierarchy. Every message names what was expected, what was found, and the file or key.

One place (`common.cli_support.run_main`) turns a `HylocError` into a one-line message and exit code 1.
"""

from __future__ import annotations


class HylocError(Exception):
    """Root of every error hyloc raises on purpose."""


class DatasetError(HylocError):
    """An NCLT file or directory is missing, malformed or inconsistent."""


class DecodeError(HylocError):
    """A bus payload or recorded message cannot be decoded (garbage, wrong schema/version/dtype/shape)."""


class ConfigError(HylocError):
    """A configuration file, flag or environment variable is invalid."""


class MapError(HylocError):
    """An NDT map file is missing, corrupt, of another version or of another world."""


class ModelError(HylocError):
    """A GP model checkpoint is missing, corrupt, of another version or of another world."""


class RecordingError(HylocError):
    """An MCAP recording cannot be written, read or recovered."""


class BusError(HylocError):
    """A Zenoh session cannot be opened or a key expression is invalid."""
