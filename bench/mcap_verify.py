"""Benchmark `hyloc replay mcap --verify`: what checking every chunk up front costs, against the replay's own read.

For each recording (default: every .mcap under recordings/), in this process, warm page cache, best of --repeat:
  verify   services.replayer.mcap_source.verify_chunks: every chunk read, CRC-checked and parsed (the --verify pass)
  read     every message of common.recording.read_recording, CRCs on (what a --rate max replay reads; its bus
           publishing comes on top, so the ratio verify / read is an upper bound of --verify's share)
The cost is one extra read and decompression of the file: ratio ~1 means --verify doubles the file work.

Usage: python bench/mcap_verify.py [FILE.mcap ...] [--repeat 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine_info import machine
from common.recording import read_recording, recording_summary
from services.replayer.mcap_source import verify_chunks

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


def best_s(fns: list[Callable[[], object]], repeat: int) -> list[float]:
    """The fastest of `repeat` runs of each fn, seconds, the fns taking turns (a shared machine only ever makes a
    run slower, and taking turns spreads its load over both)."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for fn, ts in zip(fns, times, strict=True):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return [min(ts) for ts in times]


def measure(path: Path, repeat: int) -> dict[str, object]:
    summary = recording_summary(path)
    verify, read = best_s([lambda: verify_chunks(path), lambda: sum(1 for _ in read_recording(path))], repeat)
    return {"file": str(path.relative_to(RECORDINGS.parent) if path.is_relative_to(RECORDINGS.parent) else path),
            "bytes": path.stat().st_size, "messages": summary["message_count"], "chunks": summary["chunk_count"],
            "verify_s": round(verify, 4), "read_s": round(read, 4), "verify_over_read": round(verify / read, 2),
            "verify_MB_per_s": round(path.stat().st_size / verify / 1e6, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", type=Path, help="recordings (default: every .mcap under recordings/)")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--json", action="store_true", help="print only the JSON result")
    args = ap.parse_args(argv)
    files = args.files or sorted(RECORDINGS.rglob("*.mcap"))
    info = machine("mcap", "zstandard")  # the load average before the runs: this is a shared machine
    rows = [measure(p, args.repeat) for p in files]
    if not args.json:
        for r in rows:
            print(f"{r['file']}: {r['bytes']:,} B, {r['messages']} messages in {r['chunks']} chunks: verify "
                  f"{r['verify_s']} s, read {r['read_s']} s (verify/read {r['verify_over_read']})")
    print(json.dumps({"bench": "mcap_verify", "repeat": args.repeat, "machine": info, "recordings": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
