"""Gaps in the header `seq` of the messages on a key (every hyloc Publisher numbers its messages 0, 1, 2, ...).

A forward gap counts as lost (a transport the router closed under load drops what it held, and no receiver
is told: DESIGN §5); the same seq twice in a row as a duplicate; a lower seq as a restart of the publisher (its
counter started again: nothing counts as lost, the sequence goes on from there). One publisher per key is
assumed, as the key layout has it (two publishers on one key would read as gaps and restarts). A message lost
after the last one received shows no gap: it is not counted.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class KeySeq:
    last: int
    lost: int = 0
    duplicates: int = 0
    restarts: int = 0


class SeqGaps:
    """Per key: the last seq seen and the lost / duplicate / restart counts. Not thread-safe (callers lock)."""

    def __init__(self) -> None:
        self.keys: dict[str, KeySeq] = {}

    def add(self, key: str, seq: int) -> int:
        """Record `seq` on `key`; returns how many messages this one shows lost (0 unless a forward gap)."""
        k = self.keys.get(key)
        if k is None:
            self.keys[key] = KeySeq(seq)
            return 0
        gap = 0
        if seq > k.last + 1:
            gap = seq - k.last - 1
            k.lost += gap
        elif seq == k.last:
            k.duplicates += 1
        elif seq < k.last:
            k.restarts += 1
        k.last = seq
        return gap

    def lost(self) -> int:
        return sum(k.lost for k in self.keys.values())
