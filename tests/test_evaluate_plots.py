"""Table II's figures: drawn from outcomes, and saying so when nothing localised (a partial table)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from services.evaluate.attempt import Outcome
from services.evaluate.plots import time_cdf_png, time_per_session_png

DATES = ("2012-02-12", "2012-04-29")


def outcome(index: int, method: str, session: str, time_s: float | None) -> Outcome:
    ok = time_s is not None
    return Outcome(index=index, session=session, method=method, start=0, updates=140, cpu_s=1.0, success=ok,
                   held=ok, updates_to_success=5 if ok else None, time_s=time_s, localised=ok,
                   localised_correct=ok, updates_to_localised=8 if ok else None,
                   time_to_localised_s=time_s, false_localised=False, false_localised_updates=0,
                   tracking_error_m=0.05 if ok else None)


@pytest.mark.parametrize("times", [[0.1, None, 0.3, 0.2], [None, None, None, None]], ids=["some", "none"])
def test_table2_figures_are_written_without_warnings(tmp_path: Path, times: list[float | None]) -> None:
    outs = [outcome(i, m, DATES[i % 2], t) for m in ("gp", "sc") for i, t in enumerate(times)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. matplotlib's "No artists with labels found to put in legend"
        paths = [time_per_session_png(outs, ["gp", "sc"], DATES, tmp_path / "per_session.png", "t"),
                 time_cdf_png(outs, ["gp", "sc"], tmp_path / "cdf.png", "t", success_m=0.75)]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
