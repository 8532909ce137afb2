"""Progress output: a bar on a terminal, whole lines every few seconds in a log."""

from __future__ import annotations

import io
import time

from tqdm import tqdm

from common.progress import LineProgress, progress_bar


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_a_few_whole_lines_not_one_per_update() -> None:
    log = io.StringIO()
    bar = progress_bar(total=20_000, desc="map 2012-01-08", unit="scan", file=log, interval_s=0.05)
    assert isinstance(bar, LineProgress)
    t_end = time.monotonic() + 0.3
    n = 0
    while n < 20_000:
        bar.update(1)
        bar.set_postfix(cells=n)  # refreshes on every call: must not become a line per update
        n += 1
        if n % 2000 == 0:
            time.sleep(max(0.0, (t_end - time.monotonic()) / 10))
    bar.close()
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert 2 <= len(lines) <= 15, lines  # ~0.3 s at one line per 0.05 s, plus the final line
    assert all(line.startswith("map 2012-01-08") for line in lines), lines
    assert "20000/20000" in lines[-1]


def test_a_terminal_gets_the_redrawn_bar() -> None:
    term = FakeTerminal()
    bar = progress_bar(range(3), desc="sim", file=term)
    assert type(bar) is tqdm
    assert list(bar) == [0, 1, 2]
    assert "\r" in term.getvalue()


def test_a_disabled_bar_prints_nothing_and_takes_every_call() -> None:
    log = io.StringIO()
    bar = progress_bar(total=10, desc="quiet", file=log, disable=True)
    for _ in range(10):
        bar.update(1)
        bar.set_postfix(n=1)
    bar.close()
    assert log.getvalue() == ""
