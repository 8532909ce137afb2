"""Gaps in the header `seq` of the messages on a key (every hyloc Publisher numbers its messages 0, 1, 2, ...).

A forward gap counts as lost (a transport the router closed under load drops what it held, and no receiver
is told: DESIGN §5); the same seq twice in a row as a duplicate; a seq inside a gap counted lost as late (it
came after all, out of order: it is taken off `lost`); any other lower seq as a restart of the publisher (its
counter started again: nothing counts as lost, the sequence goes on from there). So however Zenoh repeats or
reorders them, the messages received less the duplicates, plus `lost`, is what the publisher sent up to the last
one received (while it does not restart, and a late message's gap is among the key's last MAX_GAPS).
One publisher per key is assumed, as the key layout has it (two publishers on one key would read as gaps and
restarts). A message lost after the last one received shows no gap: it is not counted.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

#: the most recent gaps kept per key to recognise a late message (older gaps stay counted lost)
MAX_GAPS = 64


@dataclass
class KeySeq:
    last: int
    lost: int = 0
    duplicates: int = 0
    restarts: int = 0
    late: int = 0
    #: the gaps still counted lost, as sorted disjoint [lo, hi) ranges of seq, at most MAX_GAPS
    gaps: list[tuple[int, int]] = field(default_factory=list, repr=False)

    def take_late(self, seq: int) -> bool:
        """If `seq` lies in a gap counted lost, take it off (split the gap) and return True."""
        i = bisect.bisect_right(self.gaps, (seq, float("inf"))) - 1
        if i < 0 or not self.gaps[i][0] <= seq < self.gaps[i][1]:
            return False
        lo, hi = self.gaps.pop(i)
        self.gaps[i:i] = [r for r in ((lo, seq), (seq + 1, hi)) if r[0] < r[1]]
        self.lost -= 1
        self.late += 1
        return True


class SeqGaps:
    """Per key: the last seq seen and the lost / duplicate / late / restart counts. Not thread-safe (callers
    lock)."""

    def __init__(self) -> None:
        self.keys: dict[str, KeySeq] = {}

    def add(self, key: str, seq: int) -> int:
        """Record `seq` on `key`; returns how many messages this one shows lost (0 unless a forward gap)."""
        k = self.keys.get(key)
        if k is None:
            self.keys[key] = KeySeq(seq)
            return 0
        if seq == k.last + 1:
            k.last = seq
            return 0
        if seq > k.last:
            gap = seq - k.last - 1
            k.lost += gap
            k.gaps.append((k.last + 1, seq))
            del k.gaps[:-MAX_GAPS]
            k.last = seq
            return gap
        if seq == k.last:
            k.duplicates += 1
        elif not k.take_late(seq):
            k.restarts += 1
            k.gaps.clear()  # the old run's gaps: a seq of the new run in them is not late
            k.last = seq
        return 0

    def lost(self) -> int:
        return sum(k.lost for k in self.keys.values())
