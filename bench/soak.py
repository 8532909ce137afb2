"""Soak (issue 11): the whole pipeline at 5x real time on the `small` world for 10 minutes, memory and update time
sampled as it runs.

Processes, started the way a user would, on a private loopback bus: `hyloc router`, `hyloc record` (hyloc/**, to a
temporary MCAP, deleted at the end unless --keep-recording), `hyloc bev` (the model's BEV geometry), `hyloc gp
serve`, `hyloc mcl --init gp`, and `hyloc replay nclt --rate R --loop` of a test session, stopped after --minutes.
The world, map and System 1 model are the demo's (services/demo): OUT/small_world (made with `hyloc sim` if
missing), OUT/ndt_map.npz (made with `hyloc map build` if missing), the model of that world in OUT or models/
(run `hyloc demo` once if there is none: training is not this script's business).

Every --sample-s seconds, per process: RSS (/proc/PID/status VmRSS) and CPU seconds (/proc/PID/stat utime+stime);
per service, the update time over the window: mcl from its poses' update_ms, gp from its seeds' latency_ms (both
the services' own compute time per update), bev as CPU ms per BEV image (its process CPU over the window / the
BEVs it published: BevImage carries no timing field; this includes decoding and the Zenoh threads). At the end the
services' @info counters (in, out, dropped) and their exit summaries.

Figures: RSS at the first sample, after the first minute and at the end, its peak, and the slope of a line fitted
to RSS after the first minute (MiB/min); update time medians of the first and the last minute, and each service's CPU
ms per update over them (`*_cpu_ms_per_update`: not raised by other work on the machine, as wall times are).
bench/soak.png: RSS and update time over time, one line per service.

Usage: nice -n 5 python bench/soak.py [--minutes 10] [--rate 5] [--sample-s 5] [--out out/demo]
                                      [--session 2012-02-12] [--png bench/soak.png] [--keep-recording] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.machine_info import machine  # noqa: E402
from common import topics  # noqa: E402
from common.bus import Bus, BusConfig, Received  # noqa: E402
from common.messages import PoseEstimate, PoseSeed  # noqa: E402
from tests.support.procs import free_port, rss_mib  # noqa: E402  (the tests' process helpers)

CLK_TCK = os.sysconf("SC_CLK_TCK")
SERVICES = ("router", "recorder", "replayer", "bev", "gp", "mcl")


def cpu_s(pid: int) -> float | None:
    """utime + stime of the process (all its threads), seconds."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of proc(5), after pid and comm


class Child:
    """A service process whose output goes to a log file."""

    def __init__(self, name: str, args: list[str], port: int, log_dir: Path) -> None:
        self.name = name
        self.log = log_dir / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYLOC_CONNECT": "" if name == "router" else
               f"tcp/127.0.0.1:{port}"}
        self._f = open(self.log, "wb")  # noqa: SIM115 - the child's for its lifetime
        self.p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=REPO, env=env, stdout=self._f,
                                  stderr=subprocess.STDOUT)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, marker: str, timeout: float = 180.0) -> None:
        deadline = time.monotonic() + timeout
        while marker not in self.text():
            if self.p.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"soak: {self.name} did not start ({marker!r} not seen); log {self.log}:\n"
                                 f"{self.text()[-2000:]}")
            time.sleep(0.2)

    def stop(self, timeout: float = 60.0) -> str:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._f.close()
        done = [ln for ln in self.text().splitlines() if "done:" in ln]
        return done[-1] if done else f"(exit {self.p.returncode}, no summary)"


class Timings:
    """Per-window update times from the pipeline's own messages (handlers on Zenoh's thread: quick)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.mcl_ms: list[float] = []
        self.gp_ms: list[float] = []
        self.bevs = 0
        self.status: dict[str, int] = {}

    def on_pose(self, m: PoseEstimate, rec: Received) -> None:
        with self.lock:
            self.mcl_ms.append(float(m.update_ms))
            self.status[m.status] = self.status.get(m.status, 0) + 1

    def on_seed(self, m: PoseSeed, rec: Received) -> None:
        with self.lock:
            self.gp_ms.append(float(m.latency_ms))

    def on_bev(self, rec: Received) -> None:
        with self.lock:
            self.bevs += 1

    def take(self) -> tuple[list[float], list[float], int]:
        with self.lock:
            out = (self.mcl_ms, self.gp_ms, self.bevs)
            self.mcl_ms, self.gp_ms, self.bevs = [], [], 0
            return out


def prepare(out: Path, preset: str) -> tuple[Path, Path, Path]:
    """The demo's world, map and model (world and map made here if missing; the model must exist)."""
    from common.ndt_map import NdtMap
    from services.demo.core import DemoConfig
    from services.demo.runner import find_model

    data = out / f"{preset}_world"
    if not (data / "sim_world.json").is_file():
        print(f"soak: simulating the {preset} world into {data}", flush=True)
        subprocess.run([sys.executable, "-m", "services.cli", "sim", "--preset", preset, "--out", str(data)],
                       cwd=REPO, check=True)
    map_path = out / "ndt_map.npz"
    if not map_path.is_file():
        print(f"soak: building the NDT map -> {map_path}", flush=True)
        subprocess.run([sys.executable, "-m", "services.cli", "map", "build", "--data", str(data), "-o",
                        str(map_path)], cwd=REPO, check=True)
    world = NdtMap.load(map_path).world_id
    model = find_model(DemoConfig(out=str(out), preset=preset), out, world)
    if model is None:
        raise SystemExit(f"soak: no System 1 model of world {world} in {out} or models/: run `hyloc demo` once")
    return data, map_path, model


def fit_slope(t_s: np.ndarray, v: np.ndarray) -> float:
    """Least-squares slope of v over t, per minute (0 for fewer than 3 points)."""
    if len(t_s) < 3:
        return 0.0
    return float(np.polyfit(t_s / 60.0, v, 1)[0])


def median_or_none(x: list[float]) -> float | None:
    return round(float(np.median(x)), 3) if x else None


def plot(samples: list[dict[str, Any]], png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([s["t_s"] for s in samples]) / 60.0
    fig, (a, b) = plt.subplots(2, 1, figsize=(10, 8), sharex=True)
    for name in SERVICES:
        v = [s["rss_mib"].get(name) for s in samples]
        a.plot(t, [np.nan if x is None else x for x in v], label=name)
    a.set_ylabel("RSS (MiB)")
    a.set_title("memory per process")
    a.legend(ncol=3, fontsize=8)
    a.grid(alpha=0.3)
    for key, label in (("mcl_ms", "mcl: update_ms (median per sample)"), ("gp_ms", "gp: latency_ms (median)"),
                       ("bev_cpu_ms", "bev: CPU ms per BEV")):
        v = [s.get(key) for s in samples]
        b.plot(t, [np.nan if x is None else x for x in v], label=label)
    b.set_ylabel("ms per update")
    b.set_xlabel("minutes since the replay started")
    b.set_title("update time per service")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def window_median(samples: list[dict[str, Any]], key: str, t0: float, t1: float) -> float | None:
    """Median of the per-sample values of `key` within [t0, t1) s (each weighted by its count)."""
    vals: list[float] = []
    for s in samples:
        if t0 <= s["t_s"] < t1:
            vals.extend(s["_raw"].get(key, []))
    return median_or_none(vals)


#: per service, the sample field that counts its updates (for CPU ms per update)
UPDATE_COUNTS = {"mcl": "poses", "gp": "seeds", "bev": "bevs"}


def cpu_ms_per_update(samples: list[dict[str, Any]], name: str, t0: float, t1: float) -> float | None:
    """The process's CPU time over [t0, t1] s divided by its updates there (ms): unlike wall-clock update times
    it does not rise when other work on the machine takes the CPU away."""
    w = [s for s in samples if t0 <= s["t_s"] <= t1 and name in s["cpu_s"]]
    n = sum(s[UPDATE_COUNTS[name]] for s in w[1:])
    return round(1e3 * (w[-1]["cpu_s"][name] - w[0]["cpu_s"][name]) / n, 3) if len(w) > 1 and n else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=5.0, help="replay rate (1 = real time)")
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--out", default="out/demo", help="the demo's folder (world, map, model)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--session", default="2012-02-12")
    ap.add_argument("--png", default=str(REPO / "bench" / "soak.png"))
    ap.add_argument("--keep-recording", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    out = Path(a.out) if Path(a.out).is_absolute() else REPO / a.out
    data, map_path, model = prepare(out, a.preset)
    from common.gp_checkpoint import load_checkpoint

    work = Path(tempfile.mkdtemp(prefix="hyloc_soak_"))
    (work / "bev.json").write_text(json.dumps({"bev": load_checkpoint(model)[0]["bev_config"]}))
    recording = work / "soak.mcap"
    port = free_port()
    info = machine("eclipse-zenoh", "torch", "numpy")
    print(f"soak: {a.minutes:g} min at {a.rate:g}x of {data} {a.session}, model {model}; logs {work}", flush=True)
    kids: dict[str, Child] = {}
    samples: list[dict[str, Any]] = []
    timings = Timings()
    summaries: dict[str, str] = {}
    infos: list[dict[str, Any]] = []
    try:
        kids["router"] = Child("router", ["router", "--listen", f"tcp/127.0.0.1:{port}"], port, work)
        kids["router"].wait_for("router: listening")
        for name, args, marker in (
                ("recorder", ["record", "-o", str(recording)], "recorder: recording"),
                ("bev", ["bev", "--config", str(work / "bev.json")], "bev: "),
                ("gp", ["gp", "serve", "--model", str(model), "--map", str(map_path)], "gp serve: model"),
                ("mcl", ["mcl", "--map", str(map_path), "--init", "gp"], "mcl: init")):
            kids[name] = Child(name, args, port, work)
            kids[name].wait_for(marker)
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        with Bus("soak", conn, token=False, handle_signals=False) as bus:
            bus.subscribe_typed(bus.key(topics.MCL_POSE), PoseEstimate, timings.on_pose)
            bus.subscribe_typed(bus.key(topics.GP_SEED), PoseSeed, timings.on_seed)
            bus.subscribe(bus.key(topics.BEV), capacity=0, on_sample=timings.on_bev)
            time.sleep(1.0)
            kids["replayer"] = Child("replayer", ["replay", "nclt", "--data", str(data), "--session", a.session,
                                                  "--rate", repr(a.rate), "--loop", "--no-progress"], port, work)
            t0 = time.monotonic()
            end = t0 + 60.0 * a.minutes
            last_cpu: dict[str, float] = {}
            next_t = t0 + a.sample_s
            while time.monotonic() < end:
                time.sleep(max(0.0, next_t - time.monotonic()))
                next_t += a.sample_s
                mcl_ms, gp_ms, bevs = timings.take()
                s: dict[str, Any] = {"t_s": round(time.monotonic() - t0, 2), "rss_mib": {}, "cpu_s": {}}
                for name, k in kids.items():
                    r, c = rss_mib(k.p.pid), cpu_s(k.p.pid)
                    if r is not None and c is not None:
                        s["rss_mib"][name] = round(r, 1)
                        s["cpu_s"][name] = round(c, 2)
                bev_cpu = s["cpu_s"].get("bev")
                s["bevs"] = bevs
                s["bev_cpu_ms"] = (round(1e3 * (bev_cpu - last_cpu["bev"]) / bevs, 3)
                                   if bevs and bev_cpu is not None and "bev" in last_cpu else None)
                if bev_cpu is not None:
                    last_cpu["bev"] = bev_cpu
                s["mcl_ms"], s["gp_ms"] = median_or_none(mcl_ms), median_or_none(gp_ms)
                s["poses"], s["seeds"] = len(mcl_ms), len(gp_ms)
                s["_raw"] = {"mcl_ms": mcl_ms, "gp_ms": gp_ms,
                             "bev_cpu_ms": [s["bev_cpu_ms"]] * bevs if s["bev_cpu_ms"] is not None else []}
                samples.append(s)
                print(f"soak: {s['t_s']:7.1f} s  RSS {s['rss_mib']}  mcl {s['mcl_ms']} ms ({s['poses']})  "
                      f"gp {s['gp_ms']} ms ({s['seeds']})  bev {s['bev_cpu_ms']} CPU ms ({bevs})", flush=True)
                for name, k in kids.items():
                    if k.p.poll() is not None:
                        raise SystemExit(f"soak: {name} exited ({k.p.returncode}) during the soak: {k.text()[-1500:]}")
            summaries["replayer"] = kids["replayer"].stop()
            time.sleep(3.0)  # the last scans through bev, gp, mcl and into the recording
            infos = bus.service_infos(timeout=2.0)
    finally:
        for name in ("replayer", "mcl", "gp", "bev", "recorder", "router"):
            if name in kids:
                summaries[name] = kids[name].stop()
    size_mb = recording.stat().st_size / 1e6 if recording.exists() else 0.0
    if not a.keep_recording:
        recording.unlink(missing_ok=True)

    # ---- figures
    t = np.array([s["t_s"] for s in samples])
    per: dict[str, Any] = {}
    for name in SERVICES:
        pts = [(s["t_s"], s["rss_mib"][name]) for s in samples if name in s["rss_mib"]]
        if not pts:
            continue
        a_ = np.array(pts)
        after = a_[a_[:, 0] >= 60.0]
        at_1min = after[0, 1] if len(after) else a_[-1, 1]
        per[name] = {"rss_mib_first": float(a_[0, 1]), "rss_mib_1min": float(at_1min), "rss_mib_end": float(a_[-1, 1]),
                     "rss_mib_max": float(a_[:, 1].max()),
                     "rss_slope_mib_per_min_after_1min": round(fit_slope(after[:, 0], after[:, 1]), 3)}
    dur = float(t[-1]) if len(t) else 0.0
    update = {k: {"first_minute_ms": window_median(samples, k, 0.0, 60.0),
                  "last_minute_ms": window_median(samples, k, dur - 60.0, dur + 1.0)}
              for k in ("mcl_ms", "gp_ms", "bev_cpu_ms")}
    for name in UPDATE_COUNTS:
        update[f"{name}_cpu_ms_per_update"] = {"first_minute_ms": cpu_ms_per_update(samples, name, 0.0, 60.1),
                                               "last_minute_ms": cpu_ms_per_update(samples, name, dur - 60.0,
                                                                                          dur + 1.0)}
    counters = {i["service"]: i["counters"] for i in infos}
    result = {"bench": "soak", "machine": info, "minutes": a.minutes, "rate": a.rate, "session": a.session,
              "world": str(data), "model": str(model), "recording_mb": round(size_mb, 1), "memory": per,
              "update_time": update, "counters": counters, "mcl_status": timings.status, "summaries": summaries,
              "png": str(a.png), "samples": [{k: v for k, v in s.items() if k != "_raw"} for s in samples]}
    title = (f"hyloc soak: {a.minutes:g} min at {a.rate:g}x, {a.preset} world session {a.session}; "
             f"{info['nproc']} CPUs {info['cpu']}")
    if samples:
        plot(samples, Path(a.png), title)
    print("soak: memory (MiB) first / 1 min / end / max, slope after 1 min (MiB/min):", flush=True)
    for name, f in per.items():
        print(f"  {name:9s} {f['rss_mib_first']:7.1f} {f['rss_mib_1min']:7.1f} {f['rss_mib_end']:7.1f} "
              f"{f['rss_mib_max']:7.1f}  {f['rss_slope_mib_per_min_after_1min']:+.2f}", flush=True)
    print("soak: update time ms (medians; CPU per update), first minute / last minute:", flush=True)
    for key, u in update.items():
        print(f"  {key:24s} {u['first_minute_ms']} / {u['last_minute_ms']}", flush=True)
    print(f"soak: counters {counters}", flush=True)
    for line in summaries.values():
        print(f"  {line}", flush=True)
    if a.json:
        print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
