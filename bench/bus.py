"""Benchmark the bus: 1 MB point clouds between two processes over a Zenoh router, against raw
loopback TCP in the same run, and the recorder writing 64k-point clouds to MCAP.

Three parts, every process started the way a user would (subprocess, never fork):
  zenoh     publisher process -> `hyloc router` (services.router) -> subscriber process, with the project's
            Bus/Publisher (congestion control BLOCK, as for scans) and Subscription. The publisher stamps
            each PointCloud with the wall clock just before encoding; the subscriber reads the header
            (peek_header) in the Zenoh callback: one-way latency = receive time - stamp (same machine, same
            clock). Measured twice: as fast as possible (throughput) and paced (latency without queueing).
  tcp       the same encoded PointCloud payloads over one raw loopback TCP socket (4-byte length prefix,
            TCP_NODELAY) between two processes: the floor a transport could reach. Ratios are zenoh / tcp.
  recorder  `hyloc record` (python -m services.cli record) on the router, a publisher of N clouds of 64k points
            (~0.9 MB) at max rate and at a fixed 50/s; then the MCAP is read back: every cloud present,
            byte-identical, seq 0..N-1 (zero loss). Sustained rate = N / (first publish -> last byte on disk),
            where "on disk" is when the file last grew (the recorder flushes every 0.5 s, so this is a lower
            bound, by up to 0.5 s of run time); the drain lag (last publish -> last byte on disk) tells whether
            the fixed-rate run kept pace. Also the MCAP
            writer alone, in process, on the same payloads: the ceiling of the recorder's disk path.

The issue's target: the recorder sustains >= 50 clouds/s of 64k points with zero loss.

Usage: python bench/bus.py [--count 400] [--repeat 3] [--paced 40] [--paced-rate 20] [--rec-count 300]
                           [--rec-rate 50] [--json]
Child roles (used internally): --role zpub|zsub|tcppub|tcpsub
"""

from __future__ import annotations

import argparse
import hashlib
import json
import signal
import socket
import struct
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from machine_info import machine  # noqa: E402 - bench/ is on sys.path when a script runs

from common.messages import PointCloud, peek_header  # noqa: E402

CLOUD_1MB_POINTS = 75_000  # 14 bytes a point: ~1.05 MB payload
CLOUD_64K_POINTS = 65_536
RESULT = "RESULT "


def make_cloud(n_points: int, seed: int) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(stamp_ns=0, points=rng.normal(0, 20, (n_points, 3)).astype(np.float32),
                      intensity=rng.integers(0, 256, n_points, dtype=np.uint8),
                      ring=rng.integers(0, 32, n_points, dtype=np.uint8))


def cloud_payload(base: PointCloud, i: int, stamp_ns: int) -> bytes:
    """The i-th cloud as the publishers send it (seq i, given stamp). The recorder check rebuilds it."""
    return replace(base, stamp_ns=stamp_ns, seq=i).encode()


def summarise(recv: list[tuple[int, int, int, int]]) -> dict[str, Any]:
    """(recv_ns, stamp_ns, seq, nbytes) per message -> rate, bandwidth and latency figures."""
    if not recv:
        return {"received": 0}
    t = np.array([r[0] for r in recv], dtype=np.int64)
    lat_ms = np.array([(r[0] - r[1]) / 1e6 for r in recv])
    seqs = [r[2] for r in recv]
    nbytes = sum(r[3] for r in recv)
    span = (t[-1] - t[0]) / 1e9
    out: dict[str, Any] = {
        "received": len(recv), "lost": (max(seqs) - min(seqs) + 1) - len(set(seqs)),
        "payload_bytes": recv[0][3],
        "latency_ms_median": float(np.median(lat_ms)), "latency_ms_p90": float(np.percentile(lat_ms, 90)),
        "latency_ms_p99": float(np.percentile(lat_ms, 99)), "latency_ms_max": float(lat_ms.max()),
    }
    if len(recv) > 1 and span > 0:
        out["msgs_per_s"] = (len(recv) - 1) / span
        out["mb_per_s"] = nbytes * (len(recv) - 1) / len(recv) / span / 1e6
    return out


# ---------------------------------------------------------------- child roles
def role_zsub(args: argparse.Namespace) -> int:
    from common.bus import Bus, Received, bus_config_from_args

    recv: list[tuple[int, int, int, int]] = []
    done = threading.Event()

    def on_sample(rec: Received) -> None:  # Zenoh callback thread: header only, no copy of the body
        h = peek_header(rec.payload)
        recv.append((rec.recv_ns, h["stamp_ns"], h["seq"], len(rec.payload)))
        if len(recv) >= args.count:
            done.set()

    with Bus("benchsub", bus_config_from_args(args)) as bus:
        bus.subscribe(args.key, capacity=0, on_sample=on_sample)
        print("zsub: ready", flush=True)
        done.wait(args.timeout)
    print(RESULT + json.dumps(summarise(recv)), flush=True)
    return 0


def role_zpub(args: argparse.Namespace) -> int:
    from common.bus import Bus, bus_config_from_args, wait_for_subscribers

    base = make_cloud(args.points, args.seed)
    with Bus("benchpub", bus_config_from_args(args)) as bus:
        pub = bus.publisher(args.key, block=True)
        if not wait_for_subscribers(bus, args.key, 20.0):
            print("zpub: no subscriber", flush=True)
            return 3
        time.sleep(0.3)  # matching is seen before the route is everywhere; let it settle
        print("zpub: started", flush=True)
        t0 = time.monotonic()
        t_first = time.time_ns()
        for i in range(args.count):
            if args.rate > 0:
                delay = t0 + i / args.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            # stamp = wall clock just before encoding: latency includes encode + transport + decode
            pub.publish(replace(base, stamp_ns=time.time_ns()))
        dt = time.monotonic() - t0
        print(RESULT + json.dumps({"sent": args.count, "publish_s": dt, "first_publish_ns": t_first}), flush=True)
        time.sleep(0.5)  # let the last samples leave before the session closes
    return 0


def _recv_exact(conn: socket.socket, view: memoryview) -> None:
    got = 0
    while got < len(view):  # MSG_WAITALL: one syscall per message, the kernel assembles it
        n = conn.recv_into(view[got:], len(view) - got, socket.MSG_WAITALL)
        if n == 0:
            raise ConnectionError("peer closed")
        got += n


def role_tcpsub(args: argparse.Namespace) -> int:
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", args.port))
    srv.listen(1)
    print("tcpsub: ready", flush=True)
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    recv: list[tuple[int, int, int, int]] = []
    head = bytearray(4)
    buf = bytearray(4 << 20)
    for _ in range(args.count):
        _recv_exact(conn, memoryview(head))
        (n,) = struct.unpack("<I", head)
        if n > len(buf):
            buf = bytearray(n)
        _recv_exact(conn, memoryview(buf)[:n])
        payload = bytes(memoryview(buf)[:n])  # one copy, as the Zenoh subscriber's payload.to_bytes()
        now = time.time_ns()
        h = peek_header(payload)
        recv.append((now, h["stamp_ns"], h["seq"], n))
    conn.close()
    srv.close()
    print(RESULT + json.dumps(summarise(recv)), flush=True)
    return 0


def role_tcppub(args: argparse.Namespace) -> int:
    base = make_cloud(args.points, args.seed)
    s = socket.create_connection(("127.0.0.1", args.port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    t0 = time.monotonic()
    for i in range(args.count):
        if args.rate > 0:
            delay = t0 + i / args.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        payload = cloud_payload(base, i, time.time_ns())
        s.sendall(struct.pack("<I", len(payload)))
        s.sendall(payload)
    dt = time.monotonic() - t0
    s.close()
    print(RESULT + json.dumps({"sent": args.count, "publish_s": dt}), flush=True)
    return 0


# ---------------------------------------------------------------- orchestration
def _child(role: str, *extra: str, port: int, name: str) -> Any:
    from tests.support.procs import Proc

    return Proc([sys.executable, str(Path(__file__).resolve()), "--role", role, *extra],
                env={"HYLOC_CONNECT": f"tcp/127.0.0.1:{port}", "HYLOC_LOG": "WARNING",
                     "PYTHONPATH": str(REPO)}, name=name)


def _result(proc: Any, timeout: float) -> dict[str, Any]:
    line = proc.wait_for(RESULT, timeout)
    return json.loads(line.split(RESULT, 1)[1])


def run_zenoh(port: int, count: int, rate: float, points: int, key: str, seed: int) -> dict[str, Any]:
    sub = _child("zsub", "--count", str(count), "--key", key, "--timeout", str(60 + count / max(rate, 1)),
                 port=port, name="zsub")
    try:
        sub.wait_for("zsub: ready", 30)
        pub = _child("zpub", "--count", str(count), "--rate", str(rate), "--points", str(points), "--key", key,
                     "--seed", str(seed), port=port, name="zpub")
        try:
            sent = _result(pub, 120)
            got = _result(sub, 120)
            pub.wait(30)
        finally:
            pub.kill()
        sub.wait(30)
    finally:
        sub.kill()
    got["sent"] = sent["sent"]
    got["publish_s"] = sent["publish_s"]
    return got


def run_tcp(count: int, rate: float, points: int, seed: int) -> dict[str, Any]:
    from tests.support.procs import free_port

    port = free_port()
    sub = _child("tcpsub", "--count", str(count), "--port", str(port), port=port, name="tcpsub")
    try:
        sub.wait_for("tcpsub: ready", 30)
        pub = _child("tcppub", "--count", str(count), "--rate", str(rate), "--points", str(points),
                     "--port", str(port), "--seed", str(seed), port=port, name="tcppub")
        try:
            sent = _result(pub, 120)
            got = _result(sub, 120)
            pub.wait(30)
        finally:
            pub.kill()
        sub.wait(30)
    finally:
        sub.kill()
    got["sent"] = sent["sent"]
    got["publish_s"] = sent["publish_s"]
    return got


class FileWatcher:
    """Polls a file's size every 20 ms from a thread; `last_change` is the wall time (s) of the last growth."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.last_change = time.time()
        self._size = -1
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            size = self.path.stat().st_size if self.path.exists() else -1
            if size != self._size:
                self._size, self.last_change = size, time.time()

    def wait_quiet(self, quiet_s: float, timeout: float) -> float:
        """Wait until the file has not grown for quiet_s seconds; returns the time it last grew."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and time.time() - self.last_change < quiet_s:
            time.sleep(0.05)
        self._stop.set()
        self._t.join(1)
        return self.last_change


def run_recorder(port: int, tmp: Path, count: int, rate: float, seed: int, tag: str) -> dict[str, Any]:
    from common.recording import read_recording
    from tests.support.procs import hyloc

    out = tmp / f"rec_{tag}.mcap"
    key = "hyloc/robot0/lidar/points"
    rec = hyloc("record", "-o", str(out), "--keys", "hyloc/**", port=port, env={"HYLOC_LOG": "WARNING"},
                name="recorder")
    try:
        rec.wait_for("recorder: recording", 30)
        watcher = FileWatcher(out)
        pub = _child("zpub", "--count", str(count), "--rate", str(rate), "--points", str(CLOUD_64K_POINTS),
                     "--key", key, "--seed", str(seed), port=port, name="recpub")
        try:
            sent = _result(pub, 300)
            t_pub_done = time.time()
            t_on_disk = watcher.wait_quiet(quiet_s=1.5, timeout=120)
            pub.wait(30)
        finally:
            pub.kill()
        t_stop = time.monotonic()
        rc = rec.stop(signal.SIGINT, timeout=60)
        stop_s = time.monotonic() - t_stop
        summary_line = rec.wait_for("recorder: done", 5)
    finally:
        rec.kill()
    if rc != 0:
        raise RuntimeError(f"recorder exited {rc}:\n{rec.output()}")
    # zero loss: every cloud, byte-identical (the stamps are what the publisher wrote: take them from the
    # recorded header and rebuild the payload to compare hashes), seq 0..N-1
    base = make_cloud(CLOUD_64K_POINTS, seed)
    got = [m for m in read_recording(out) if m.key == key]
    seqs = [m.sequence for m in got]
    identical = sum(
        hashlib.sha256(m.payload).digest()
        == hashlib.sha256(cloud_payload(base, m.sequence, m.publish_time_ns)).digest() for m in got)
    first_ns = sent["first_publish_ns"]
    on_disk_s = t_on_disk - first_ns / 1e9
    log_span = (got[-1].log_time_ns - got[0].log_time_ns) / 1e9 if len(got) > 1 else float("nan")
    return {
        "target_rate": rate if rate > 0 else "max", "sent": sent["sent"], "recorded": len(got),
        "lost": sent["sent"] - len(set(seqs)), "seq_contiguous": seqs == list(range(sent["sent"])),
        "byte_identical": identical, "payload_bytes": len(got[0].payload) if got else 0,
        "publish_clouds_per_s": sent["sent"] / sent["publish_s"] if sent["publish_s"] > 0 else float("inf"),
        "receive_clouds_per_s": (len(got) - 1) / log_span if len(got) > 1 else float("nan"),
        "sustained_clouds_per_s": len(got) / on_disk_s,
        "drain_lag_s": max(0.0, t_on_disk - t_pub_done),
        "stop_s": stop_s, "mcap_bytes": out.stat().st_size, "recorder_summary": summary_line.strip(),
    }


def run_writer_only(tmp: Path, count: int, seed: int) -> dict[str, Any]:
    """The MCAP writer alone, in this process (zstd chunks, as the recorder configures it): the ceiling of
    the recorder's disk path, measured in the same run."""
    from common.recording import RecordingWriter

    base = make_cloud(CLOUD_64K_POINTS, seed)
    payloads = [cloud_payload(base, i, 1_700_000_000_000_000_000 + i) for i in range(count)]
    enc = base.encoding()
    path = tmp / "writer_only.mcap"
    t0 = time.perf_counter()
    w = RecordingWriter(path)
    for i, p in enumerate(payloads):
        w.write("hyloc/robot0/lidar/points", p, enc, 1_700_000_000_000_000_000 + i)
    w.close()
    dt = time.perf_counter() - t0
    return {"clouds_per_s": count / dt, "mb_per_s": sum(map(len, payloads)) / dt / 1e6,
            "compression_ratio": sum(map(len, payloads)) / path.stat().st_size}


def _fmt(r: dict[str, Any]) -> str:
    return (f"{r.get('msgs_per_s', float('nan')):7.1f} msg/s {r.get('mb_per_s', float('nan')):7.1f} MB/s  "
            f"latency median {r['latency_ms_median']:6.2f} ms  p90 {r['latency_ms_p90']:6.2f}  "
            f"p99 {r['latency_ms_p99']:6.2f}  max {r['latency_ms_max']:6.2f}  "
            f"(received {r['received']}/{r['sent']}, lost {r['lost']})")


def orchestrate(args: argparse.Namespace) -> int:
    from tests.support.procs import free_port, router

    figures: dict[str, Any] = {"machine": machine("eclipse-zenoh", "mcap"), "config": {
        "count": args.count, "repeat": args.repeat, "paced": args.paced, "paced_rate": args.paced_rate,
        "rec_count": args.rec_count, "rec_rate": args.rec_rate, "points_1mb": CLOUD_1MB_POINTS,
        "points_rec": CLOUD_64K_POINTS}}
    m = figures["machine"]
    print(f"machine: {m['nproc']} cores, {m['cpu']}, Python {m['python']}, zenoh {m['zenoh']}, mcap {m['mcap']}")
    t_all = time.monotonic()
    port = free_port()
    r = router(port)
    try:
        key = "hyloc/robot0/lidar/points"
        # max-rate runs alternate zenoh / tcp `repeat` times; the best of each is kept (a shared machine
        # only ever makes a run slower), every run's rate is in the JSON
        zruns, truns = [], []
        for _ in range(args.repeat):
            zruns.append(run_zenoh(port, args.count, 0.0, CLOUD_1MB_POINTS, key, args.seed))
            truns.append(run_tcp(args.count, 0.0, CLOUD_1MB_POINTS, args.seed))
        figures["zenoh_max"] = max(zruns, key=lambda r: r.get("msgs_per_s", 0.0))
        figures["tcp_max"] = max(truns, key=lambda r: r.get("msgs_per_s", 0.0))
        figures["zenoh_max"]["all_msgs_per_s"] = [r.get("msgs_per_s") for r in zruns]
        figures["tcp_max"]["all_msgs_per_s"] = [r.get("msgs_per_s") for r in truns]
        figures["zenoh_paced"] = run_zenoh(port, args.paced, args.paced_rate, CLOUD_1MB_POINTS, key, args.seed)
        figures["tcp_paced"] = run_tcp(args.paced, args.paced_rate, CLOUD_1MB_POINTS, args.seed)
        zm, tm = figures["zenoh_max"], figures["tcp_max"]
        zp, tp = figures["zenoh_paced"], figures["tcp_paced"]
        figures["ratios"] = {
            "throughput_zenoh_over_tcp": zm.get("mb_per_s", 0) / tm["mb_per_s"] if tm.get("mb_per_s") else None,
            "paced_latency_median_zenoh_over_tcp": zp["latency_ms_median"] / tp["latency_ms_median"],
        }
        payload_mb = zm["payload_bytes"] / 1e6
        print(f"\n1 point cloud = {zm['payload_bytes']} bytes ({payload_mb:.2f} MB), pub -> sub in separate processes")
        print(f"zenoh (via router), max rate:  {_fmt(zm)}  [best of {args.repeat}: "
              f"{', '.join(f'{v:.0f}' for v in zm['all_msgs_per_s'])} msg/s]")
        print(f"tcp loopback,       max rate:  {_fmt(tm)}  [best of {args.repeat}: "
              f"{', '.join(f'{v:.0f}' for v in tm['all_msgs_per_s'])} msg/s]")
        print(f"zenoh (via router), {args.paced_rate:g}/s:      {_fmt(zp)}")
        print(f"tcp loopback,       {args.paced_rate:g}/s:      {_fmt(tp)}")
        ra = figures["ratios"]
        print(f"ratio zenoh/tcp: throughput {ra['throughput_zenoh_over_tcp']:.2f}, "
              f"paced median latency {ra['paced_latency_median_zenoh_over_tcp']:.2f}")

        with tempfile.TemporaryDirectory(prefix="hyloc_bench_bus_") as tmp:
            wo = figures["writer_only"] = run_writer_only(Path(tmp), args.rec_count, args.seed)
            print(f"\nMCAP writer alone (in process, zstd): {wo['clouds_per_s']:.1f} clouds/s of {CLOUD_64K_POINTS} "
                  f"points, {wo['mb_per_s']:.0f} MB/s, compression {wo['compression_ratio']:.2f}x")
            for tag, rate in (("max", 0.0), (f"{args.rec_rate:g}hz", args.rec_rate)):
                rr = run_recorder(port, Path(tmp), args.rec_count, rate, args.seed, tag)
                figures[f"recorder_{tag}"] = rr
                print(f"\nrecorder, {rr['sent']} clouds of {CLOUD_64K_POINTS} points ({rr['payload_bytes']} bytes) "
                      f"at {tag}: recorded {rr['recorded']}, lost {rr['lost']}, seq contiguous "
                      f"{rr['seq_contiguous']}, byte-identical {rr['byte_identical']}/{rr['sent']}")
                print(f"  published {rr['publish_clouds_per_s']:.1f}/s, received {rr['receive_clouds_per_s']:.1f}/s, "
                      f"sustained to disk {rr['sustained_clouds_per_s']:.1f}/s (drain lag "
                      f"{rr['drain_lag_s']:.2f} s), stop {rr['stop_s']:.2f} s, MCAP {rr['mcap_bytes'] / 1e6:.1f} MB")
                print(f"  {rr['recorder_summary']}")
    finally:
        r.stop(signal.SIGINT, timeout=20)
    rm = figures[f"recorder_{args.rec_rate:g}hz"]
    # met: zero loss and byte-identical at both rates, the fixed-rate run kept pace (on disk within a second
    # of the last publish) and the max-rate run sustained >= 50/s to disk
    rx = figures["recorder_max"]
    figures["target_met"] = bool(
        rm["lost"] == 0 and rm["byte_identical"] == rm["sent"] and rm["drain_lag_s"] <= 1.0
        and rx["lost"] == 0 and rx["byte_identical"] == rx["sent"] and rx["sustained_clouds_per_s"] >= 50.0)
    figures["wall_s"] = time.monotonic() - t_all
    print(f"\ntarget (>= 50 clouds/s of 64k points, zero loss): {'met' if figures['target_met'] else 'NOT met'}; "
          f"total {figures['wall_s']:.1f} s")
    if args.json:
        print(json.dumps(figures))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=400, help="1 MB clouds per max-rate run")
    ap.add_argument("--repeat", type=int, default=3, help="max-rate runs of each transport (best kept)")
    ap.add_argument("--paced", type=int, default=40, help="1 MB clouds per paced (latency) run")
    ap.add_argument("--paced-rate", type=float, default=20.0, help="clouds/s of the paced runs")
    ap.add_argument("--rec-count", type=int, default=300, help="64k-point clouds per recorder run")
    ap.add_argument("--rec-rate", type=float, default=50.0, help="clouds/s of the fixed-rate recorder run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures last")
    ap.add_argument("--role", choices=("zpub", "zsub", "tcppub", "tcpsub"), help=argparse.SUPPRESS)
    ap.add_argument("--key", default="hyloc/robot0/lidar/points", help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--points", type=int, default=CLOUD_1MB_POINTS, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--timeout", type=float, default=120.0, help=argparse.SUPPRESS)
    if argv is None:
        argv = sys.argv[1:]
    if "--role" in argv:
        from common.bus import add_bus_arguments
        add_bus_arguments(ap)
    args = ap.parse_args(argv)
    if args.role:
        return {"zpub": role_zpub, "zsub": role_zsub, "tcppub": role_tcppub, "tcpsub": role_tcpsub}[args.role](args)
    return orchestrate(args)


if __name__ == "__main__":
    sys.exit(main())
