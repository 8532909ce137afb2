"""Status core: message rates and bandwidth per key over a time window, from receive events."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class KeyRate:
    key: str
    messages: int
    bytes: int
    hz: float
    bytes_per_s: float
    last_seq: int | None
    lost: int  # gaps in the header seq counter seen within the window


class RateTracker:
    """Counts messages per key between `start_ns` and the time of `report(now_ns)`."""

    def __init__(self, start_ns: int) -> None:
        self.start_ns = start_ns
        self._counts: dict[str, list[int]] = {}
        self._seq: dict[str, int] = {}
        self._lost: dict[str, int] = {}

    def add(self, key: str, nbytes: int, seq: int | None = None) -> None:
        c = self._counts.setdefault(key, [0, 0])
        c[0] += 1
        c[1] += nbytes
        if seq is not None:
            prev = self._seq.get(key)
            if prev is not None and seq > prev + 1:
                self._lost[key] = self._lost.get(key, 0) + seq - prev - 1
            self._seq[key] = seq

    def report(self, now_ns: int) -> list[KeyRate]:
        span = max((now_ns - self.start_ns) / 1e9, 1e-9)
        return [KeyRate(k, n, b, n / span, b / span, self._seq.get(k), self._lost.get(k, 0))
                for k, (n, b) in sorted(self._counts.items())]


def format_rate(bytes_per_s: float) -> str:
    for unit, scale in (("GB/s", 1e9), ("MB/s", 1e6), ("kB/s", 1e3)):
        if bytes_per_s >= scale:
            return f"{bytes_per_s / scale:.1f} {unit}"
    return f"{bytes_per_s:.0f} B/s"


def format_table(services: list[tuple[str, str]], rates: list[KeyRate], window_s: float) -> str:
    lines = [f"services alive ({len(services)}):"]
    lines += [f"  {robot}/{svc}" for robot, svc in services] or ["  (none)"]
    lines.append(f"keys over the last {window_s:.1f} s ({len(rates)}):")
    if not rates:
        lines.append("  (no messages)")
    width = max((len(r.key) for r in rates), default=0)
    for r in rates:
        lost = f", {r.lost} lost" if r.lost else ""
        lines.append(f"  {r.key.ljust(width)}  {r.hz:8.1f} Hz  {format_rate(r.bytes_per_s):>10}  "
                     f"({r.messages} msgs{lost})")
    return "\n".join(lines)
