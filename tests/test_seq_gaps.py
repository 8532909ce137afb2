"""Seq-gap counting (common/seq_gaps.py) and a service's `lost` counter (common/bus.py ServiceStats.count_seq)."""

from __future__ import annotations

import logging

import pytest

from common.bus import LOST_LOG_PERIOD_S, ServiceStats
from common.seq_gaps import MAX_GAPS, SeqGaps


def test_forward_gaps_are_lost_repeats_are_duplicates_and_a_lower_seq_is_a_restart() -> None:
    g = SeqGaps()
    shown = [g.add("a", s) for s in (0, 1, 2, 5, 5, 6, 9, 0, 1, 3)]
    assert shown == [0, 0, 0, 2, 0, 0, 2, 0, 0, 1]
    a = g.keys["a"]
    assert (a.last, a.lost, a.duplicates, a.restarts) == (3, 5, 1, 1)
    assert g.add("b", 7) == 0 and g.keys["b"].lost == 0  # a key's first message shows nothing lost
    assert g.lost() == 5


def test_service_stats_count_lost_per_key_and_log_once_per_period(caplog: pytest.LogCaptureFixture) -> None:
    now = [0.0]
    stats = ServiceStats()
    caplog.set_level(logging.WARNING, logger="hyloc.bus")
    for t, key, seq in ((0.0, "k/a", 0), (0.1, "k/a", 4), (0.2, "k/a", 6), (0.3, "k/b", 0), (0.4, "k/b", 1),
                        (LOST_LOG_PERIOD_S + 0.5, "k/a", 10)):
        now[0] = t
        stats.count_seq(key, seq, clock=lambda: now[0])
    assert stats.totals()["lost"] == 3 + 1 + 3 and stats.lost_by_key() == {"k/a": 7}
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 2, msgs  # the gap at 0.2 s falls in the first period: counted, not logged
    assert msgs[0].startswith("k/a: 3 messages lost") and "3 on this key in all" in msgs[0]
    assert msgs[1].startswith("k/a: 4 messages lost") and "7 on this key in all" in msgs[1]  # 1 + 3 since


def test_a_late_message_is_taken_off_lost_and_the_sequence_goes_on() -> None:
    g = SeqGaps()
    received = (0, 1, 5, 3, 6, 6, 2, 9, 8, 10, 4)  # 3, 2, 8 and 4 late; 6 twice; 7 never comes
    for s in received:
        g.add("a", s)
    a = g.keys["a"]
    assert (a.last, a.lost, a.late, a.duplicates, a.restarts) == (10, 1, 4, 1, 0)
    assert a.gaps == [(7, 8)]
    assert len(received) - a.duplicates + a.lost == 11  # every message up to the last received, or counted lost


def test_old_gaps_are_forgotten_and_a_restart_clears_them() -> None:
    g = SeqGaps()
    for s in range(0, 2 * (MAX_GAPS + 2), 2):  # every other message lost
        g.add("a", s)
    a = g.keys["a"]
    assert len(a.gaps) == MAX_GAPS and a.lost == MAX_GAPS + 1
    g.add("a", 1)  # its gap is forgotten: a lower seq outside the kept gaps reads as a restart
    assert (a.late, a.restarts, a.last, a.gaps) == (0, 1, 1, [])
