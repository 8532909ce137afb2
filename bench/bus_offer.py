"""What a subscription's intake costs per message, in process (no network): `Subscription.offer`, which Zenoh's
callback thread runs for every sample, with and without the seq-gap count (common.seq_gaps, the `lost` counter).

Baseline, in the same run: the same payloads offered with a non-hyloc encoding, so no header is read (the intake
as it was before `lost` was counted). Messages: Odometry (~0.4 KB, the densest stream: 100 Hz in NCLT) and
PointCloud of 75 000 points (~1 MB). Prints microseconds per message (best of --repeat) and the ratio.

Usage: .venv/bin/python bench/bus_offer.py [--count 20000] [--repeat 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.bus import Received, ServiceStats, Subscription
from common.geometry import Pose
from common.messages import Message, Odometry, PointCloud


class _NoSession:
    """Subscription declares on a Zenoh session; the bench hands samples to `offer` directly."""

    def declare_subscriber(self, key_expr: str, callback: object) -> None:
        return None


def payloads(msg: Message, n: int) -> list[bytes]:
    """n encodings of `msg` with seq 0..n-1 (what one publisher sends)."""
    out = []
    for seq in range(n):
        wire = msg.to_wire()
        wire["seq"] = seq
        out.append(msgpack.packb(wire, use_bin_type=True))
    return out


def per_message_us(data: list[bytes], encoding: str, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        sub = Subscription(_NoSession(), "k", ServiceStats(), capacity=0)  # type: ignore[arg-type]
        recs = [Received("hyloc/robot0/k", p, encoding, 0) for p in data]
        t0 = time.perf_counter()
        for r in recs:
            sub.offer(r)
        best = min(best, (time.perf_counter() - t0) / len(recs) * 1e6)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=20000, help="messages per run (clouds: a tenth)")
    ap.add_argument("--repeat", type=int, default=5, help="runs, best taken")
    ap.add_argument("--json", action="store_true", help="(the JSON object is always printed last)")
    args = ap.parse_args(argv)
    odom = Odometry(stamp_ns=1, T_odom_base=Pose(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0])),
                    covariance=np.eye(6))
    pts = np.random.default_rng(0).normal(size=(75_000, 3)).astype(np.float32)
    cloud = PointCloud(stamp_ns=1, points=pts, intensity=np.zeros(len(pts), np.uint8),
                       ring=np.zeros(len(pts), np.uint8))
    result = {}
    for name, msg, n in (("odometry", odom, args.count), ("cloud_1MB", cloud, max(args.count // 10, 10))):
        data = payloads(msg, n)
        counted = per_message_us(data, msg.encoding(), args.repeat)
        baseline = per_message_us(data, "application/octet-stream", args.repeat)
        result[name] = {"bytes": len(data[0]), "offer_us": round(counted, 2), "baseline_us": round(baseline, 2),
                        "ratio": round(counted / baseline, 2), "added_us": round(counted - baseline, 2)}
        print(f"{name}: {len(data[0])} bytes, offer with the seq count {counted:.2f} us, without {baseline:.2f} us "
              f"(x{counted / baseline:.2f}, +{counted - baseline:.2f} us)", flush=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
