"""Benchmark `hyloc replay nclt --rate max`: is the replayer limited by the bus or by decoding?

One NCLT session (by default a simulated one, `hyloc sim --preset small`, written to a temporary folder;
or `--data DIR --session D`), every process started the way a user would (subprocess, never fork), all meeting
at a `hyloc router` on a private port. In the default peer mode (the project's) the sender and the subscriber
find each other through the router and then connect directly (the router's CPU while streaming shows it);
`--bus-mode client` sends every sample through the router.
  replay      `hyloc replay nclt --rate max` -> a subscriber process on `hyloc/<robot>/**` that counts
              `lidar/points` (scans/s, MB/s, between the first and the last scan received) and every message.
  bus         baseline: a publisher process sending the same number of pre-encoded PointClouds, each the size
              of the matching scan of the session, at max rate on `lidar/points` (project Bus, congestion
              control BLOCK, as the replayer's), to the same subscriber. The ceiling the bus puts on scans.
  bus_stream  baseline: the replayer's whole stream (100 Hz odometry, per-scan odometry, ground truth, scans;
              same keys, same order), built and encoded before the clock starts, then put at max rate: what the
              bus costs for everything the replayer sends, without the replayer's per-message Python work.
In process (this process, no bus):
  decode      `NcltSession.scan(i)` for every scan (scans/s; best of --repeat passes, warm page cache).
  source      the replayer's NcltSource through the timing core: build, seq stamp (the wire map with the seq, as
              `Publisher.publish` does) and encode every message (scans/s), timed per message kind, and profiled
              once with cProfile (where the time goes).
While each bus run streams, /proc is sampled (every 20 ms, 10 ms ticks: coarse on the sub-second baseline
runs) for the CPU of the sender (whole process and its main, Python, thread), the router and the subscriber:
a sender main thread near 1.0 core is CPU-bound in Python.

Ratios replay / decode, replay / bus, replay / bus_stream and replay / source say what limits the replayer.
Bus runs alternate replay, bus, bus_stream --repeat times; the best of each is kept (a shared machine only
ever makes a run slower); every run's rate is in the JSON.

Usage: python bench/replay.py [--data DIR --session D] [--max-scans K] [--repeat 2] [--bus-mode peer|client]
                              [--profile-top 12] [--json]
Child roles (used internally): --role sub|pub
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from machine_info import machine  # bench/ is on sys.path when a script runs

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

RESULT = "RESULT "
DATE = "2012-02-12"
KIND_NAMES = ("odom_100hz", "scan_odom", "ground_truth", "scan")  # NcltSource kinds 0..3


# ---------------------------------------------------------------- the session and its window

def wire_bytes(msg: Any, seq: int = 0) -> bytes:
    """Encode as `Publisher.publish` does: the wire map with the publisher's seq, packed once."""
    wire = msg.to_wire()
    wire["seq"] = seq
    return msgpack.packb(wire, use_bin_type=True)

def open_session(data: str, session: str) -> Any:
    from common.nclt import NcltSession

    return NcltSession.open(data, session)


def window_end_s(stamps_ns: np.ndarray, max_scans: int | None) -> float | None:
    """--end (s after the first scan) that keeps exactly the first `max_scans` scans (None: all).
    Midway between scan K-1 and scan K, so float rounding cannot move the cut onto a scan."""
    if max_scans is None or max_scans >= len(stamps_ns):
        return None
    rel = stamps_ns - stamps_ns[0]
    return float(rel[max_scans - 1] + rel[max_scans]) / 2 / 1e9


def timing_config(end_s: float | None) -> Any:
    from services.replayer.core import ReplayTimingConfig

    return ReplayTimingConfig(rate=None, end_s=end_s)


def scan_points(session: Any, n_scans: int) -> list[int]:
    """Points of each of the first n scans, from the file sizes (8 bytes a record; nothing decoded)."""
    return [session.scan_path(i).stat().st_size // 8 for i in range(n_scans)]


# ---------------------------------------------------------------- child roles
def role_sub(args: argparse.Namespace) -> int:
    """Count every message on hyloc/<robot>/** and the scans on lidar/points; done at --count scans (then a
    short linger for the trailing replay/status), or at --timeout."""
    from common.bus import Bus, Received, bus_config_from_args
    from common.topics import LIDAR_POINTS

    scans: list[tuple[int, int]] = []  # (recv_ns, bytes)
    first_any = [0]
    last_any = [0]
    by_key: dict[str, int] = defaultdict(int)
    done = threading.Event()
    suffix = "/" + LIDAR_POINTS

    def on_sample(rec: Received) -> None:  # Zenoh callback thread: count only
        if not first_any[0]:
            first_any[0] = rec.recv_ns
        last_any[0] = rec.recv_ns
        by_key[rec.key] += 1
        if rec.key.endswith(suffix):
            scans.append((rec.recv_ns, len(rec.payload)))
            if len(scans) >= args.count:
                done.set()

    cfg = bus_config_from_args(args)
    with Bus("benchsub", cfg) as bus:
        bus.subscribe(f"hyloc/{cfg.robot}/**", capacity=0, on_sample=on_sample)
        print("sub: ready", flush=True)
        done.wait(args.timeout)
        time.sleep(0.3)
    out: dict[str, Any] = {"scans": len(scans), "messages": sum(by_key.values()),
                           "by_key": dict(by_key), "first_any_ns": first_any[0], "last_any_ns": last_any[0]}
    if scans:
        t = np.array([s[0] for s in scans], dtype=np.int64)
        out.update(first_scan_ns=int(t[0]), last_scan_ns=int(t[-1]), scan_bytes=int(sum(s[1] for s in scans)))
        span = (t[-1] - t[0]) / 1e9
        if len(scans) > 1 and span > 0:
            # n-1 intervals between the first and the last scan; bytes of all but the first
            out["scans_per_s"] = (len(scans) - 1) / span
            out["mb_per_s"] = (out["scan_bytes"] - scans[0][1]) / span / 1e6
        # every message received up to the last scan (the stream ends with a scan; status may trail it)
        span_all = (t[-1] - first_any[0]) / 1e9
        if span_all > 0:
            out["messages_per_s"] = out["messages"] / span_all
    print(RESULT + json.dumps(out), flush=True)
    return 0


def _stream_payloads(session: Any, end_s: float | None, robot: str) -> list[tuple[str, bytes, str, bool]]:
    """The replayer's stream, encoded: (key, payload, encoding, is_scan) in publish order."""
    from services.replayer.core import Timeline
    from services.replayer.nclt_source import NcltSource

    out = []
    for s in Timeline(NcltSource(session, robot), timing_config(end_s)):
        msg = s.item.build(s.shift_ns, s.pass_index)
        out.append((s.item.key, msg.encode(), msg.encoding(), s.item.is_scan))
    return out


def _scan_payloads(points: list[int], seed: int, robot: str) -> list[tuple[str, bytes, str, bool]]:
    """One PointCloud a scan, as many points as that scan, random content, encoded (seq i, stamp i)."""
    from common import topics
    from common.messages import PointCloud

    rng = np.random.default_rng(seed)
    n_max = max(points)
    xyz = rng.normal(0, 20, (n_max, 3)).astype(np.float32)
    inten = rng.integers(0, 256, n_max, dtype=np.uint8)
    ring = rng.integers(0, 32, n_max, dtype=np.uint8)
    key = topics.key(topics.LIDAR_POINTS, robot)
    out = []
    for i, n in enumerate(points):
        pc = PointCloud(stamp_ns=1_700_000_000_000_000_000 + i, seq=i, points=xyz[:n], intensity=inten[:n],
                        ring=ring[:n])
        out.append((key, pc.encode(), pc.encoding(), True))
    return out


def role_pub(args: argparse.Namespace) -> int:
    """Pre-encode (untimed), then put every payload at max rate with BLOCK publishers, one per key."""
    from common import topics
    from common.bus import Bus, bus_config_from_args, wait_for_subscribers

    cfg = bus_config_from_args(args)
    session = open_session(args.data, args.session)
    if args.what == "stream":
        payloads = _stream_payloads(session, args.end, cfg.robot)
    else:
        payloads = _scan_payloads(scan_points(session, args.count), args.seed, cfg.robot)
    with Bus("benchpub", cfg) as bus:
        pubs = {k: bus.publisher(k, block=True) for k in {p[0] for p in payloads}}
        scan_key = topics.key(topics.LIDAR_POINTS, cfg.robot)
        if not wait_for_subscribers(bus, scan_key, 20.0):
            print("pub: no subscriber", flush=True)
            return 3
        time.sleep(0.3)  # matching is seen before the route is everywhere; let it settle
        print("pub: started", flush=True)
        t0 = time.perf_counter()
        for key, payload, enc, _ in payloads:
            pubs[key].put_raw(payload, enc)
        dt = time.perf_counter() - t0
        print(RESULT + json.dumps({"sent": len(payloads), "publish_s": dt}), flush=True)
        time.sleep(0.5)  # let the last samples leave before the session closes
    return 0


# ---------------------------------------------------------------- CPU sampling (/proc)
_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(stat_path: str) -> float | None:
    try:
        with open(stat_path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _TCK  # utime + stime (fields 14, 15 of stat)


class CpuSampler:
    """Samples (wall time, CPU seconds) of processes and their main threads every `period` s from a thread;
    `cores(name, t0, t1)` = CPU seconds used in [t0, t1] / (t1 - t0) (linear between samples)."""

    def __init__(self, pids: dict[str, int], period: float = 0.02) -> None:
        self.paths = {}
        for name, pid in pids.items():
            self.paths[name] = f"/proc/{pid}/stat"
            self.paths[name + "_main_thread"] = f"/proc/{pid}/task/{pid}/stat"
        self.samples: dict[str, list[tuple[float, float]]] = {k: [] for k in self.paths}
        self._stop = threading.Event()
        self._period = period
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while True:
            now = time.time()
            for k, p in self.paths.items():
                v = _cpu_s(p)
                if v is not None:
                    self.samples[k].append((now, v))
            if self._stop.wait(self._period):
                return

    def stop(self) -> None:
        self._stop.set()
        self._t.join(2)

    def cores(self, name: str, t0: float, t1: float) -> float | None:
        s = self.samples.get(name, [])
        if len(s) < 2 or t1 <= t0 or s[0][0] > t0 or s[-1][0] < t1:
            return None
        t = np.array([x[0] for x in s])
        c = np.array([x[1] for x in s])
        return float((np.interp(t1, t, c) - np.interp(t0, t, c)) / (t1 - t0))


# ---------------------------------------------------------------- bus runs (orchestration)
def _env(port: int) -> dict[str, str]:
    return {"HYLOC_CONNECT": f"tcp/127.0.0.1:{port}", "HYLOC_LOG": "WARNING", "PYTHONPATH": str(REPO)}


def _child(role: str, *extra: str, port: int, name: str) -> Any:
    from tests.support.procs import Proc

    return Proc([sys.executable, str(Path(__file__).resolve()), "--role", role, *extra], env=_env(port), name=name)


def _result(proc: Any, timeout: float) -> dict[str, Any]:
    line = proc.wait_for(RESULT, timeout)
    return json.loads(line.split(RESULT, 1)[1])


def run_bus(kind: str, port: int, router_pid: int, args: argparse.Namespace, n_scans: int,
            end_s: float | None) -> dict[str, Any]:
    """One run: subscriber, then the sender (`replay`: the real replayer; `bus` / `bus_stream`: the pub role).
    Returns the subscriber's figures, the sender's wall time and the CPU of every process while scans flowed."""
    from tests.support.procs import Proc

    mode = ["--mode", args.bus_mode]
    sub = _child("sub", "--count", str(n_scans), "--timeout", str(args.timeout), *mode, port=port, name="sub")
    sampler = None
    try:
        sub.wait_for("sub: ready", 30)
        if kind == "replay":
            cmd = [sys.executable, "-m", "services.cli", "replay", "nclt", "--data", args.data, "--session",
                   args.session, "--rate", "max", "--no-progress", "--wait-subscribers", "20", *mode]
            if end_s is not None:
                cmd += ["--end", repr(end_s)]
            sender = Proc(cmd, env=_env(port), name="replayer")
        else:
            extra = ["--what", "stream" if kind == "bus_stream" else "scans", "--data", args.data,
                     "--session", args.session, "--count", str(n_scans), "--seed", str(args.seed), *mode]
            if end_s is not None:
                extra += ["--end", repr(end_s)]
            sender = _child("pub", *extra, port=port, name=kind)
        sampler = CpuSampler({"sender": sender.p.pid, "router": router_pid, "subscriber": sub.p.pid})
        t_start = time.monotonic()
        try:
            got = _result(sub, args.timeout + 30)
            rc = sender.wait(60)
            sender_wall_s = time.monotonic() - t_start
        finally:
            sender.kill()
        sampler.stop()
        if rc != 0:
            raise RuntimeError(f"{kind} sender exited {rc}:\n{sender.output()}")
        if kind != "replay":
            got["sender"] = _result(sender, 1)
        sub.wait(30)
    finally:
        if sampler is not None:
            sampler.stop()
        sub.kill()
    got["kind"] = kind
    got["sender_process_wall_s"] = sender_wall_s  # includes start-up (imports, session open, matching)
    got["lost_scans"] = n_scans - got["scans"]
    if got.get("last_scan_ns"):
        t0, t1 = got["first_scan_ns"] / 1e9, got["last_scan_ns"] / 1e9
        got["cpu_cores_while_streaming"] = {k: sampler.cores(k, t0, t1) for k in sampler.paths}
    return got


# ---------------------------------------------------------------- in-process baselines
def run_decode(session: Any, n_scans: int, repeat: int) -> dict[str, Any]:
    best = 0.0
    nbytes = 0
    for _ in range(repeat):
        nbytes = 0
        t0 = time.perf_counter()
        for i in range(n_scans):
            nbytes += session.scan(i).points_base.shape[0]
        dt = time.perf_counter() - t0
        best = max(best, n_scans / dt)
    return {"scans_per_s": best, "points_per_scan_mean": nbytes / n_scans}


def run_source(session: Any, end_s: float | None, repeat: int) -> dict[str, Any]:
    """The replayer's build + seq + encode path in process (no bus), timed per message kind: best pass of `repeat`."""
    from services.replayer.core import Timeline
    from services.replayer.nclt_source import NcltSource

    src = NcltSource(session)
    cfg = timing_config(end_s)
    best: dict[str, Any] | None = None
    for _ in range(repeat):
        per_kind_s = [0.0] * 4
        per_kind_n = [0] * 4
        kinds = iter(src.kinds.tolist())
        n_scans = 0
        nbytes = 0
        t0 = time.perf_counter()
        for s in Timeline(src, cfg):
            k = next(kinds)  # Timeline keeps source order; the window only cuts the tail (start 0, no topics)
            tk = time.perf_counter()
            payload = wire_bytes(s.item.build(s.shift_ns, s.pass_index))  # as Publisher.publish
            per_kind_s[k] += time.perf_counter() - tk
            per_kind_n[k] += 1
            nbytes += len(payload)
            n_scans += s.item.is_scan
        dt = time.perf_counter() - t0
        r = {"scans_per_s": n_scans / dt, "messages_per_s": sum(per_kind_n) / dt, "seconds": dt,
             "messages": sum(per_kind_n), "scans": n_scans, "bytes": nbytes,
             "per_kind": {KIND_NAMES[k]: {"messages": per_kind_n[k], "seconds": per_kind_s[k],
                                          "us_per_message": 1e6 * per_kind_s[k] / max(per_kind_n[k], 1)}
                          for k in range(4)}}
        if best is None or r["scans_per_s"] > best["scans_per_s"]:
            best = r
    assert best is not None
    return best


def run_profile(session: Any, end_s: float | None, top: int) -> dict[str, Any]:
    """cProfile of one pass of build + encode (the replayer's main thread minus the bus put)."""
    from services.replayer.core import Timeline
    from services.replayer.nclt_source import NcltSource

    src = NcltSource(session)
    cfg = timing_config(end_s)

    def one_pass() -> None:
        for s in Timeline(src, cfg):
            wire_bytes(s.item.build(s.shift_ns, s.pass_index))

    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.runcall(one_pass)
    total = time.perf_counter() - t0
    st = pstats.Stats(prof, stream=io.StringIO())
    rows = []
    for (file, line, fn), (_cc, nc, tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        rows.append({"function": f"{Path(file).name}:{line}({fn})", "ncalls": nc, "tottime_s": tt, "cumtime_s": ct})
    by_tot = sorted(rows, key=lambda r: -r["tottime_s"])[:top]
    by_cum = [r for r in sorted(rows, key=lambda r: -r["cumtime_s"]) if "nclt_source" in r["function"]
              or "geometry" in r["function"] or "messages" in r["function"] or "nclt_io" in r["function"]][:top]
    return {"profiled_s": total, "top_tottime": by_tot, "top_cumtime_project": by_cum}


# ---------------------------------------------------------------- report
def _best(runs: list[dict[str, Any]]) -> dict[str, Any]:
    b = dict(max(runs, key=lambda r: r.get("scans_per_s", 0.0)))
    b["all_scans_per_s"] = [r.get("scans_per_s") for r in runs]
    return b


def _cpu_str(r: dict[str, Any]) -> str:
    c = r.get("cpu_cores_while_streaming") or {}

    def f(k: str) -> str:
        v = c.get(k)
        return "?" if v is None else f"{v:.2f}"

    return (f"cpu cores: sender {f('sender')} (main thread {f('sender_main_thread')}), router {f('router')}, "
            f"subscriber {f('subscriber')}")


def verdict(fig: dict[str, Any]) -> str:
    """Which limit the replayer's scan rate sits at (within 20 %). Below both the bus and decoding, the serial
    model says how much is the main thread's build + encode: one thread builds, encodes and puts every message,
    so its time per scan is about 1 / source + 1 / bus_stream."""
    r = fig["ratios"]
    if r["replay_over_bus"] >= 0.8:
        return "bus-limited (replay within 20% of the bus-only scan rate)"
    if r["replay_over_decode"] >= 0.8:
        return "decode-limited (replay within 20% of the decode-only scan rate)"
    src = fig["source"]
    kind, pk = max(src["per_kind"].items(), key=lambda kv: kv[1]["seconds"])
    share_build = (1 / src["scans_per_s"]) / (1 / fig["serial_model_scans_per_s"])
    return (f"neither bus- nor decode-limited (replay/bus {r['replay_over_bus']:.3f}, replay/decode "
            f"{r['replay_over_decode']:.3f}); replay/serial model {r['replay_over_serial_model']:.2f}: the "
            f"replayer's per-message build + encode in Python is {100 * share_build:.0f}% of the modelled time "
            f"per scan, {kind} messages {100 * pk['seconds'] / src['seconds']:.0f}% of that "
            f"({pk['messages']} messages at {pk['us_per_message']:.0f} us each)")


def orchestrate(args: argparse.Namespace) -> int:
    from tests.support.procs import free_port, router

    t_all = time.monotonic()
    fig: dict[str, Any] = {"machine": machine("numpy", "eclipse-zenoh")}
    m = fig["machine"]
    print(f"machine: {m['nproc']} cores, {m['cpu']}, Python {m['python']}, numpy {m['numpy']}, zenoh {m['zenoh']}, "
          f"load {', '.join(f'{x:.2f}' for x in m['loadavg_at_start'])}")
    with tempfile.TemporaryDirectory(prefix="hyloc_bench_replay_") as tmp:
        if args.data is None:
            args.data, args.session = str(Path(tmp) / "sim"), DATE
            t0 = time.monotonic()
            subprocess.run([sys.executable, "-m", "services.cli", "sim", "--preset", args.preset, "--out", args.data,
                            "--sessions", DATE, "--no-progress", "--log-level", "WARNING"],
                           cwd=REPO, check=True, stdout=subprocess.DEVNULL)
            fig["sim_s"] = time.monotonic() - t0
            print(f"simulated session {DATE} (preset {args.preset}) in {fig['sim_s']:.1f} s")
        session = open_session(args.data, args.session)
        end_s = window_end_s(session.stamps_ns, args.max_scans)
        n_scans = len(session) if end_s is None else int(args.max_scans)
        points = scan_points(session, n_scans)
        src_msgs = _count_stream(session, end_s)
        fig["config"] = {"data": args.data, "session": args.session, "scans": n_scans, "end_s": end_s,
                         "bus_mode": args.bus_mode,
                         "repeat": args.repeat, "points_per_scan_mean": float(np.mean(points)),
                         "stream_messages": src_msgs}
        print(f"session {args.session}: {n_scans} scans ({float(np.mean(points)):.0f} points each on average), "
              f"{src_msgs} messages in the replay stream ({src_msgs / n_scans:.1f} per scan)")

        fig["decode"] = run_decode(session, n_scans, args.repeat)
        fig["source"] = run_source(session, end_s, args.repeat)
        d, s = fig["decode"], fig["source"]
        print(f"\nin process: decode (NcltSession.scan)   {d['scans_per_s']:8.1f} scans/s")
        print(f"in process: source (build + seq + encode) {s['scans_per_s']:8.1f} scans/s, "
              f"{s['messages_per_s']:8.0f} msg/s")
        for name, pk in s["per_kind"].items():
            print(f"    {name:13s} {pk['messages']:6d} msgs  {pk['us_per_message']:8.1f} us/msg  "
                  f"{pk['seconds']:6.3f} s ({100 * pk['seconds'] / s['seconds']:4.1f}% of the pass)")

        port = free_port()
        r = router(port)
        runs: dict[str, list[dict[str, Any]]] = {"replay": [], "bus": [], "bus_stream": []}
        try:
            for _ in range(args.repeat):
                for kind in runs:
                    runs[kind].append(run_bus(kind, port, r.p.pid, args, n_scans, end_s))
        finally:
            r.stop(timeout=20)
        for kind, rs in runs.items():
            fig[kind] = _best(rs)
        if args.profile_top > 0:
            fig["profile"] = run_profile(session, end_s, args.profile_top)

    rp, bs, bst = fig["replay"], fig["bus"], fig["bus_stream"]
    # one thread builds + encodes (source) and puts (bus_stream) every message: the times per scan add up
    fig["serial_model_scans_per_s"] = 1 / (1 / s["scans_per_s"] + 1 / bst["scans_per_s"])
    fig["ratios"] = {
        "replay_over_serial_model": rp.get("scans_per_s", 0.0) / fig["serial_model_scans_per_s"],
        "replay_over_decode": rp.get("scans_per_s", 0.0) / d["scans_per_s"],
        "replay_over_bus": rp.get("scans_per_s", 0.0) / bs["scans_per_s"],
        "replay_over_bus_stream": rp.get("scans_per_s", 0.0) / bst["scans_per_s"],
        "replay_over_source": rp.get("scans_per_s", 0.0) / s["scans_per_s"],
    }
    print(f"\nsender -> subscriber process, {args.bus_mode} mode on a private hyloc router ({n_scans} scans; "
          f"best of {args.repeat}):")
    for kind, label in (("replay", "hyloc replay --rate max"), ("bus", "bus, scans only"),
                        ("bus_stream", "bus, whole stream")):
        x = fig[kind]
        print(f"  {label:24s} {x.get('scans_per_s', float('nan')):8.1f} scans/s {x.get('mb_per_s', float('nan')):7.1f} "
              f"MB/s {x.get('messages_per_s', float('nan')):8.0f} msg/s  received {x['scans']}/{n_scans} scans, "
              f"{x['messages']} msgs  [{', '.join(f'{v:.0f}' for v in x['all_scans_per_s'] if v)}]")
        print(f"  {'':24s} {_cpu_str(x)}")
    ra = fig["ratios"]
    print(f"\nratios: replay/decode {ra['replay_over_decode']:.3f}, replay/bus {ra['replay_over_bus']:.3f}, "
          f"replay/bus_stream {ra['replay_over_bus_stream']:.3f}, replay/source {ra['replay_over_source']:.3f}; "
          f"serial model (1 / (1/source + 1/bus_stream)) {fig['serial_model_scans_per_s']:.1f} scans/s, "
          f"replay/model {ra['replay_over_serial_model']:.2f}")
    fig["verdict"] = verdict(fig)
    print(f"verdict: {fig['verdict']}")
    if "profile" in fig:
        p = fig["profile"]
        print(f"\ncProfile of one build + seq + encode pass ({p['profiled_s']:.2f} s under the profiler), by own time:")
        for row in p["top_tottime"]:
            print(f"  {row['tottime_s']:7.3f} s own {row['cumtime_s']:7.3f} s cum {row['ncalls']:8d} calls  "
                  f"{row['function']}")
        print("project functions by cumulative time:")
        for row in p["top_cumtime_project"]:
            print(f"  {row['cumtime_s']:7.3f} s cum {row['ncalls']:8d} calls  {row['function']}")
    fig["wall_s"] = time.monotonic() - t_all
    print(f"\ntotal {fig['wall_s']:.1f} s")
    if args.json:
        print(json.dumps(fig))
    return 0


def _count_stream(session: Any, end_s: float | None) -> int:
    from services.replayer.nclt_source import NcltSource

    return NcltSource(session).count_in_window(timing_config(end_s))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", metavar="DIR", help="NCLT root (default: simulate one session in a temp folder)")
    ap.add_argument("--session", default=DATE, metavar="D", help=f"session date (default {DATE})")
    ap.add_argument("--preset", default="small", help="hyloc sim preset when simulating (default small)")
    ap.add_argument("--max-scans", type=int, metavar="K", help="replay only the first K scans (default: all)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each kind (best kept)")
    ap.add_argument("--profile-top", type=int, default=12, help="rows of the cProfile table (0: no profile)")
    ap.add_argument("--bus-mode", choices=("peer", "client"), default="peer",
                    help="Zenoh mode of the sender and the subscriber: peer (the project default: they meet at the "
                         "router, then connect to each other directly) or client (every sample through the router)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds a bus run may take")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures last")
    ap.add_argument("--role", choices=("sub", "pub"), help=argparse.SUPPRESS)
    ap.add_argument("--what", choices=("scans", "stream"), default="scans", help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--end", type=float, default=None, help=argparse.SUPPRESS)
    if argv is None:
        argv = sys.argv[1:]
    if "--role" in argv:
        from common.bus import add_bus_arguments
        add_bus_arguments(ap)
    args = ap.parse_args(argv)
    if args.max_scans is not None and args.max_scans < 2:
        ap.error("--max-scans must be >= 2 (a rate needs two scans)")
    if args.role:
        return {"sub": role_sub, "pub": role_pub}[args.role](args)
    return orchestrate(args)


if __name__ == "__main__":
    sys.exit(main())
