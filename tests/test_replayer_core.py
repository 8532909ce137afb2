"""The replayer's timing core (services/replayer/core.py): due times at rate R and max, the
--start/--end window, the key filter, looping with shifted stamps, and its config validation."""

from __future__ import annotations

import argparse
import itertools
import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.config import build_config
from common.errors import ConfigError
from services.replayer.core import ReplayItem, ReplayTimingConfig, Scheduled, Timeline, parse_rate, sleep_needed_s

T0 = 1_326_030_975_000_000_000
MS = 1_000_000
ODOM = "hyloc/robot0/odom"
SCAN = "hyloc/robot0/lidar/points"
GT = "hyloc/robot0/ground_truth"


class Source:
    """A session of 20 items over 1.9 s: a scan every 100 ms starting at 0, odometry at 50 ms past,
    ground truth with each scan; counts how often it is opened (once per pass)."""

    def __init__(self, n_scans: int = 10) -> None:
        self.opened = 0
        self.items: list[ReplayItem] = []
        for i in range(n_scans):
            t = T0 + i * 100 * MS
            self.items.append(ReplayItem(t, GT, payload=b"gt%d" % i))
            self.items.append(ReplayItem(t, SCAN, payload=b"scan%d" % i, is_scan=True))
            self.items.append(ReplayItem(t + 50 * MS, ODOM, payload=b"odom%d" % i))

    def __call__(self) -> Iterator[ReplayItem]:
        self.opened += 1
        return iter(self.items)


def cfg(**kw: object) -> ReplayTimingConfig:
    return build_config(ReplayTimingConfig, None, kw)


def test_rate_one_and_two() -> None:
    src = Source()
    sched = list(Timeline(src, cfg()))
    assert [s.item for s in sched] == src.items
    assert [s.due_ns for s in sched] == [s.item.t_ns - T0 for s in sched]
    assert {(s.pass_index, s.shift_ns) for s in sched} == {(0, 0)}
    fast = list(Timeline(src, cfg(rate=2.0)))
    assert [s.due_ns for s in fast] == [(s.item.t_ns - T0) // 2 for s in fast]
    slow = list(Timeline(src, cfg(rate=0.5)))
    assert slow[-1].due_ns == 2 * (src.items[-1].t_ns - T0)
    assert src.opened == 3


def test_rate_max_is_due_immediately() -> None:
    for c in (cfg(rate="max"), cfg(rate="MAX"), ReplayTimingConfig(rate=None)):
        assert c.rate is None
        sched = list(Timeline(Source(), c))
        assert len(sched) == 30 and {s.due_ns for s in sched} == {0}
    # through build_config a None override means "flag not given": the default rate 1.0 stays
    assert cfg(rate=None).rate == 1.0


def test_start_end_window_relative_to_first_item() -> None:
    src = Source()
    sched = list(Timeline(src, cfg(start_s=0.25, end_s=0.65)))
    rel = [s.item.t_ns - T0 for s in sched]
    assert rel == sorted(r for r in (it.t_ns - T0 for it in src.items) if 250 * MS <= r < 650 * MS)
    assert rel[0] == 250 * MS and rel[-1] == 600 * MS  # start inclusive, end exclusive
    # due times count from the first item played, not from the session's start
    assert [s.due_ns for s in sched] == [r - rel[0] for r in rel]
    assert list(Timeline(src, cfg(start_s=5.0))) == []  # a window past the end plays nothing


def test_topic_filter_by_key_expression() -> None:
    src = Source()
    odom = list(Timeline(src, cfg(topics=["hyloc/*/odom"])))
    assert [s.item.key for s in odom] == [ODOM] * 10
    # due times count from the first item played (the first odometry), 100 ms apart
    assert [s.due_ns for s in odom] == [s.item.t_ns - odom[0].item.t_ns for s in odom]
    both = list(Timeline(src, cfg(topics=["hyloc/robot0/lidar/**", GT])))
    assert {s.item.key for s in both} == {SCAN, GT} and len(both) == 20
    assert list(Timeline(src, cfg(topics=["hyloc/robot1/**"]))) == []
    # the window is measured from the first item of the source, whatever the filter
    late = list(Timeline(src, cfg(topics=[ODOM], start_s=0.1, end_s=0.3)))
    assert [s.item.t_ns - T0 for s in late] == [150 * MS, 250 * MS]


def _take(tl: Timeline, n: int) -> list[Scheduled]:
    return list(itertools.islice(tl, n))


def test_loop_repeats_with_monotonic_stamps_and_continuing_due_times() -> None:
    src = Source()
    sched = _take(Timeline(src, cfg(loop=True)), 3 * 30 + 5)
    n = len(src.items)
    span = (src.items[-1].t_ns - src.items[0].t_ns) + (src.items[-1].t_ns - src.items[0].t_ns) // (n - 1)
    for k in range(3):
        chunk = sched[k * n:(k + 1) * n]
        assert [s.item for s in chunk] == src.items
        assert {s.pass_index for s in chunk} == {k}
        assert {s.shift_ns for s in chunk} == {k * span}
    assert src.opened == 4  # opened once per pass
    stamps = [s.item.t_ns + s.shift_ns for s in sched]
    assert all(b >= a for a, b in itertools.pairwise(stamps))
    # the last item of a pass comes before the first item of the next: stamps strictly increase there
    assert stamps[n] > stamps[n - 1]
    dues = [s.due_ns for s in sched]
    assert all(b >= a for a, b in itertools.pairwise(dues))
    assert dues[n] == span and dues[2 * n] == 2 * span
    assert [d - span for d in dues[n:2 * n]] == dues[:n]


def test_loop_at_rate_two_and_max() -> None:
    src = Source()
    sched = _take(Timeline(src, cfg(loop=True, rate=2.0)), 60)
    assert sched[30].due_ns == sched[30].shift_ns // 2
    assert sched[30].shift_ns > 0
    sched = _take(Timeline(Source(), cfg(loop=True, rate="max")), 61)
    assert {s.due_ns for s in sched} == {0}
    assert sched[60].pass_index == 2 and sched[60].shift_ns > sched[30].shift_ns > 0


def test_loop_with_window_repeats_the_window() -> None:
    src = Source()
    sched = _take(Timeline(src, cfg(loop=True, start_s=0.2, end_s=0.4, topics=[SCAN])), 6)
    assert [s.item.payload for s in sched] == [b"scan2", b"scan3"] * 3
    assert [s.shift_ns for s in sched] == [0, 0, 200 * MS, 200 * MS, 400 * MS, 400 * MS]
    assert [s.due_ns for s in sched] == [0, 100 * MS, 200 * MS, 300 * MS, 400 * MS, 500 * MS]


def test_loop_ends_when_a_pass_is_empty() -> None:
    assert list(Timeline(Source(), cfg(loop=True, start_s=10.0))) == []
    one = Source(1)
    one.items = one.items[1:2]
    sched = _take(Timeline(one, cfg(loop=True)), 3)
    assert [s.shift_ns for s in sched] == [0, 100 * MS, 200 * MS]  # one item: 100 ms per pass


# ---------------------------------------------------------------- config and flags
@pytest.mark.parametrize("kw", [dict(start_s=2.0, end_s=2.0), dict(start_s=2.0, end_s=1.0), dict(end_s=0.0),
                                dict(end_s=-1.0), dict(start_s=-0.5)])
def test_window_validation(kw: dict[str, float]) -> None:
    with pytest.raises(ConfigError, match=r"command line: invalid ReplayTimingConfig: (end_s|start_s)"):
        cfg(**kw)


@pytest.mark.parametrize("rate", [0, 0.0, -1.0, float("inf"), float("nan"), "fast", "2"])
def test_rate_validation(rate: object) -> None:
    with pytest.raises(ConfigError, match=r"rate: .*rate must be a positive number or max"):
        cfg(rate=rate)


def test_config_file_and_defaults(tmp_path: Path) -> None:
    d = cfg()
    assert (d.rate, d.start_s, d.end_s, d.loop, d.topics) == (1.0, 0.0, None, False, None)
    p = tmp_path / "replay.json"
    p.write_text(json.dumps({"rate": "max", "start_s": 1.5, "end_s": 3, "loop": True, "topics": [ODOM]}))
    c = build_config(ReplayTimingConfig, p)
    assert (c.rate, c.start_s, c.end_s, c.loop, c.topics) == (None, 1.5, 3.0, True, [ODOM])
    p.write_text(json.dumps({"rate": 2, "bogus": 1}))
    with pytest.raises(ConfigError, match=r"replay\.json: .*bogus"):
        build_config(ReplayTimingConfig, p)


@pytest.mark.parametrize(("text", "want"), [("max", "max"), (" MAX ", "max"), ("1", 1.0), ("2.5", 2.5),
                                            ("0.01", 0.01), ("1e1", 10.0)])
def test_parse_rate(text: str, want: object) -> None:
    assert parse_rate(text) == want


@pytest.mark.parametrize("text", ["0", "-1", "inf", "nan", "fast", ""])
def test_parse_rate_rejects(text: str) -> None:
    with pytest.raises(ValueError):
        parse_rate(text)
    p = argparse.ArgumentParser()
    p.add_argument("--rate", type=parse_rate)
    with pytest.raises(SystemExit):
        p.parse_args(["--rate", text])


def test_parse_rate_feeds_the_config() -> None:
    assert cfg(rate=parse_rate("max")).rate is None
    assert cfg(rate=parse_rate("3")).rate == 3.0


def test_sleep_needed() -> None:
    assert sleep_needed_s(1_500 * MS, 1_000 * MS) == pytest.approx(0.5)
    assert sleep_needed_s(1_000 * MS, 1_200 * MS) == 0.0
    assert sleep_needed_s(0, 0) == 0.0
