"""Progress bars for long work that read well in a terminal and in a log file.

On a terminal `progress_bar` is a plain tqdm bar. Anywhere else (CI, `... > build.log`, a service under
systemd) a redrawn bar would write a `\\r` line per update — megabytes for a map build — so there it
prints one plain line every `interval_s` seconds (and a final one), same text as the bar.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from typing import IO, Any

from tqdm import tqdm

#: Seconds between two lines when the output is not a terminal.
LOG_INTERVAL_S = 10.0


class LineProgress(tqdm):
    """tqdm that writes whole lines (newline-terminated), at most one every `mininterval` seconds."""

    _last_line_t = float("-inf")

    def refresh(self, nolock: bool = False, lock_args: Any = None) -> None:
        # set_postfix / set_description refresh on every call: in a log that would be a line per update again
        if self.disable:
            return
        now = self._time()
        if now - self._last_line_t < self.mininterval:
            return
        self._last_line_t = now
        super().refresh(nolock=nolock, lock_args=lock_args)

    @staticmethod
    def status_printer(file: IO[str]) -> Callable[[str], None]:
        def print_status(s: str) -> None:
            if s.strip():
                file.write(s.rstrip() + "\n")
                file.flush()

        return print_status


class _NoBareNewlines:
    """The log stream, minus the bare newline tqdm writes after its last status on close (whole lines
    already end in one)."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def write(self, s: str) -> int:
        return 0 if s == "\n" else self.stream.write(s)

    def flush(self) -> None:
        self.stream.flush()


def is_terminal(stream: Any) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:  # a closed stream
        return False


def progress_bar(iterable: Iterable[Any] | None = None, *, file: IO[str] | None = None,
             interval_s: float = LOG_INTERVAL_S, **kwargs: Any) -> tqdm:
    """A tqdm bar (same arguments) on a terminal; a LineProgress writing a line every interval_s
    seconds otherwise. Writes to stderr unless `file` is given."""
    out = sys.stderr if file is None else file
    if is_terminal(out):
        return tqdm(iterable, file=out, **kwargs)
    kwargs.pop("dynamic_ncols", None)
    kwargs["mininterval"] = max(float(kwargs.get("mininterval", 0.0)), interval_s)
    kwargs.setdefault("ascii", True)
    return LineProgress(iterable, file=_NoBareNewlines(out), **kwargs)
