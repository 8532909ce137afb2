"""Replayer timing core, shared by the NCLT and MCAP sources (DESIGN §6).

Pure: no bus, no files, no wall clock. A source yields `ReplayItem`s in time order; the core
applies the --start/--end window (seconds from the first item), the key filter, looping (each
pass shifted so stamps stay monotonic where the source allows it) and computes, for rate R, when
each item is due relative to the start of playback. The node sleeps until then and publishes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from pydantic import Field, field_validator

from common.config import ServiceConfig
from common.topics import key_matches


@dataclass(frozen=True)
class ReplayItem:
    """One message to publish: its sensor time t_ns (the clock of the timeline), the full key, and
    either payload bytes (MCAP: byte-identical) or a factory `build(shift_ns, pass_index)` that makes
    the message with stamps shifted by `shift_ns` (NCLT looping). `event`: a replay/status event this
    item starts (a kidnap jump: its `stamp_ns` unshifted), announced once however many items carry it."""

    t_ns: int
    key: str
    payload: bytes | None = None
    encoding: str = ""
    build: Callable[[int, int], Any] | None = field(default=None, compare=False)
    is_scan: bool = False
    event: dict[str, Any] | None = field(default=None, compare=False)


class ReplayTimingConfig(ServiceConfig):
    """--rate R|max, --start/--end (seconds from the first item), --loop, --topics."""

    rate: float | None = Field(default=1.0, description="1.0 = real time; null = as fast as possible (--rate max)")
    start_s: float = Field(default=0.0, ge=0)
    end_s: float | None = Field(default=None, gt=0)
    loop: bool = False
    topics: list[str] | None = Field(default=None, description="key expressions to replay (default: all)")

    @field_validator("rate", mode="before")
    @classmethod
    def _positive(cls, v: Any) -> float | None:
        if isinstance(v, str) and v.strip().lower() == "max":
            return None
        if v is not None and (not isinstance(v, int | float) or not math.isfinite(v) or v <= 0):
            raise ValueError("rate must be a positive number or max")
        return v

    @field_validator("end_s")
    @classmethod
    def _after_start(cls, v: float | None, info: Any) -> float | None:
        if v is not None and v <= info.data.get("start_s", 0.0):
            raise ValueError(f"end ({v}) must be after start ({info.data.get('start_s', 0.0)})")
        return v


def parse_rate(text: str) -> float | str:
    """argparse type for --rate: `max` stays "max" (the config turns it into None), else a positive float."""
    if text.strip().lower() == "max":
        return "max"
    v = float(text)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(text)
    return v


@dataclass(frozen=True)
class Scheduled:
    """An item with its due time (ns after playback start; 0 for --rate max) and its loop pass."""

    item: ReplayItem
    due_ns: int
    pass_index: int
    shift_ns: int  # added to stamps of this pass (NCLT sources), 0 on the first pass


class Timeline:
    """Windowing, filtering, looping and pacing of a source.

    `open_source()` is called once per pass and returns the items in time order. `span_ns` of a
    pass is (last - first) plus one mean item interval, so pass k+1 starts that much later in
    sensor time than pass k (stamps stay monotonic when the source applies `shift_ns`).
    """

    def __init__(self, open_source: Callable[[], Iterable[ReplayItem]], cfg: ReplayTimingConfig) -> None:
        self.open_source = open_source
        self.cfg = cfg

    def _window(self, items: Iterable[ReplayItem]) -> Iterator[ReplayItem]:
        t0: int | None = None
        start = int(self.cfg.start_s * 1e9)
        end = None if self.cfg.end_s is None else int(self.cfg.end_s * 1e9)
        for it in items:
            if t0 is None:
                t0 = it.t_ns
            rel = it.t_ns - t0
            if rel < start:
                continue
            if end is not None and rel >= end:
                break
            if self.cfg.topics is not None and not any(key_matches(e, it.key) for e in self.cfg.topics):
                continue
            yield it

    def __iter__(self) -> Iterator[Scheduled]:
        rate = self.cfg.rate
        first_t: int | None = None
        shift = 0
        offset_due = 0  # due time of the start of the current pass
        pass_index = 0
        while True:
            n, t_first, t_last = 0, None, None
            for it in self._window(self.open_source()):
                if t_first is None:
                    t_first = it.t_ns
                t_last = it.t_ns
                if first_t is None:
                    first_t = it.t_ns
                due = 0 if rate is None else offset_due + int((it.t_ns - t_first) / rate)
                yield Scheduled(it, due, pass_index, shift)
                n += 1
            if not self.cfg.loop or n == 0 or t_first is None or t_last is None:
                return
            gap = (t_last - t_first) // max(n - 1, 1) if n > 1 else 100_000_000
            span = t_last - t_first + gap
            shift += span
            offset_due += 0 if rate is None else int(span / rate)
            pass_index += 1


def sleep_needed_s(due_ns: int, elapsed_ns: int) -> float:
    """Seconds to wait before publishing an item due at `due_ns`, `elapsed_ns` into playback."""
    return max(0.0, (due_ns - elapsed_ns) / 1e9)
