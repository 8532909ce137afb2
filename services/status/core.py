"""Status core: message rates and bandwidth per key over a time window, from receive events.

Bad input (issue 11): every message on a key counts for its rate, whatever its payload (a payload whose
header does not decode is counted bad by the node and has no seq here). From the header seq (common.seq_gaps):
a forward gap counts as lost, the same seq again as a duplicate, a lower seq as a restart of the publisher.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from common.seq_gaps import SeqGaps


@dataclass
class KeyRate:
    key: str
    messages: int
    bytes: int
    hz: float
    bytes_per_s: float
    last_seq: int | None
    lost: int  # gaps in the header seq counter seen within the window
    duplicates: int = 0  # the same seq twice in a row
    restarts: int = 0  # the seq went back (a restarted publisher)
    late: int = 0  # came out of order, after a gap counted lost (and taken off it)


class RateTracker:
    """Counts messages per key between `start_ns` and the time of `report(now_ns)`."""

    def __init__(self, start_ns: int) -> None:
        self.start_ns = start_ns
        self._counts: dict[str, list[int]] = {}
        self._seq = SeqGaps()

    def add(self, key: str, nbytes: int, seq: int | None = None) -> None:
        c = self._counts.setdefault(key, [0, 0])
        c[0] += 1
        c[1] += nbytes
        if seq is not None:
            self._seq.add(key, seq)

    def report(self, now_ns: int) -> list[KeyRate]:
        span = max((now_ns - self.start_ns) / 1e9, 1e-9)
        out = []
        for k, (n, b) in sorted(self._counts.items()):
            q = self._seq.keys.get(k)
            out.append(KeyRate(k, n, b, n / span, b / span, None if q is None else q.last, 0 if q is None else q.lost,
                               0 if q is None else q.duplicates, 0 if q is None else q.restarts,
                               0 if q is None else q.late))
        return out


def format_rate(bytes_per_s: float) -> str:
    for unit, scale in (("GB/s", 1e9), ("MB/s", 1e6), ("kB/s", 1e3)):
        if bytes_per_s >= scale:
            return f"{bytes_per_s / scale:.1f} {unit}"
    return f"{bytes_per_s:.0f} B/s"


def _short(keys: list[str], robot: str) -> str:
    prefix = f"hyloc/{robot}/"
    return ", ".join(k.removeprefix(prefix) for k in keys) or "-"


def _backlog(queued: dict[str, dict[str, int]], robot: str) -> str:
    """The queues that ever held a message: now and at their peak, against their byte bound."""
    mib = 2.0**20
    return "; ".join(f"{_short([k], robot)} {q['messages']} msgs {q['bytes'] / mib:.1f} MiB now, peak "
                     f"{q['peak_messages']} msgs {q['peak_bytes'] / mib:.1f} of {q['max_bytes'] / mib:.0f} MiB"
                     for k, q in sorted(queued.items()) if q.get("peak_messages"))


def format_table(services: list[tuple[str, str]], rates: list[KeyRate], window_s: float,
                 infos: list[dict[str, Any]] | None = None) -> str:
    """Services (with what they publish/subscribe and their counters when they answered hyloc/@info),
    then the keys seen in the window with their rates."""
    by_name: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for info in infos or []:
        by_name.setdefault((str(info.get("robot")), str(info.get("service"))), []).append(info)
    lines = [f"services alive ({len(services)}):"]
    for robot, svc in services:
        found = by_name.get((robot, svc))
        if not found:
            lines.append(f"  {robot}/{svc}")
            continue
        for info in found:
            c = info.get("counters", {})
            lost = f" lost {c['lost']}" if c.get("lost") else ""  # older services send no `lost`
            lost += f" unnumbered {c['unnumbered']}" if c.get("unnumbered") else ""
            lines.append(f"  {robot}/{svc}  pid {info.get('pid')}  in {c.get('in', 0)} out {c.get('out', 0)} "
                         f"dropped {c.get('dropped', 0)} bad {c.get('bad', 0)}{lost}")
            lines.append(f"      publishes {_short(info.get('publishes', []), robot)}; "
                         f"subscribes {_short(info.get('subscribes', []), robot)}")
            backlog = _backlog(info.get("queued", {}), robot)  # older services send no `queued`
            if backlog:
                lines.append(f"      queued {backlog}")
    if not services:
        lines.append("  (none)")
    lines.append(f"keys over the last {window_s:.1f} s ({len(rates)}):")
    if not rates:
        lines.append("  (no messages)")
    width = max((len(r.key) for r in rates), default=0)
    for r in rates:
        lost = (f", {r.lost} lost" if r.lost else "") + (f", {r.duplicates} duplicate" if r.duplicates else "") \
            + (f", {r.restarts} restarts" if r.restarts else "") + (f", {r.late} late" if r.late else "")
        lines.append(f"  {r.key.ljust(width)}  {r.hz:8.1f} Hz  {format_rate(r.bytes_per_s):>10}  "
                     f"({r.messages} msgs{lost})")
    return "\n".join(lines)
