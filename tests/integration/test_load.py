"""Load (issue 11): the whole pipeline fed at `--rate max` with a deliberately slow subscriber on `hyloc/**`.

Router, recorder (`hyloc/**`), `hyloc bev`, `hyloc gp serve` (an untrained model of the tiny world: the
mechanics, not System 1's accuracy), `hyloc mcl --init gp` and a slow subscriber (this module run as a script:
a bounded queue of SLOW_CAPACITY samples, SLOW_SLEEP_S of sleep per sample taken) on a private loopback bus;
`hyloc replay nclt --rate max --loop` plays the tiny world's test session for LOAD_S seconds, then stops.

Asserted:
- memory: every process's RSS (/proc/PID/status VmRSS, sampled every RSS_PERIOD_S) stays bounded: after a
  warm-up of WARMUP_S it never exceeds the warm-up's peak by more than RSS_GROWTH_BOUND_MIB, and the mean of
  the last third of the run exceeds the mean of the middle third by at most RSS_DRIFT_BOUND_MIB (a leak of
  more than ~DRIFT/(LOAD_S/3) MiB/s would fail it);
- accounting, exactly, from the services' own counters (`hyloc status --json`, i.e. @info, and their exit
  summaries) against what the replayer published (its timeline's first `out` items, counted per key):
  every message published reaches each subscriber or is counted `lost` by it (a gap in the publisher's seq:
  Zenoh closes the transport to a receiver stalled past its wait_before_close, 5 s, which a loaded 2-core CI
  machine once did to mcl: tests/integration/test_bus_loss.py reproduces it); every scan reaching bev/mcl is
  either processed, dropped from its bounded queue (counted) or skipped for lack of odometry (counted); every
  BEV reaching gp is a seed, a drop or a refusal; the slow subscriber's intake is taken + dropped + left queued;
- the recorder: per key, what the recording holds is what was published, and the difference summed over all
  keys equals the recorder's `dropped` plus `lost` counters (in its summary and in the MCAP's
  hyloc.recorder.stats); every process's Zenoh warnings (RUST_LOG=warn) are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common import topics
from common.bus import Bus, BusConfig
from common.nclt import NcltSession
from common.ndt_map import NdtMap
from common.recording import read_recording
from services.replayer.core import ReplayTimingConfig, Timeline
from services.replayer.nclt_source import NcltSource
from tests.mcl_fixtures import SIM_TEST, TinySim, make_tiny_sim, sim_available
from tests.support.procs import Proc, free_port, hyloc, router, rss_mib

pytestmark = [pytest.mark.integration, pytest.mark.skipif(not sim_available(), reason="hyloc sim is not installed")]

SESSION = SIM_TEST[0]
LOAD_S = 36.0  # seconds of --rate max replay (about 4 passes of the 300-scan session)
WARMUP_S = 8.0  # first queues filled, first model calls, allocator arenas grown
RSS_PERIOD_S = 0.5
#: queues are bounded by count (bev/mcl scans 64, gp BEVs 64, slow subscriber SLOW_CAPACITY), so past the
#: warm-up RSS may move only by allocator noise, plus what waits in the recorder's queue: it falls behind in
#: bursts (a zstd chunk closing while 2 cores serve 7 processes), on a slower CI machine by 13 MiB in the last
#: third. That is a backlog, not a leak: each process's bounds get the most its queues ever held (@info
#: `queued`), and the recorder's queue is capped at RECORDER_QUEUE_BYTES (its default, 2 GiB, would not bound it).
RSS_GROWTH_BOUND_MIB = 32.0
RSS_DRIFT_BOUND_MIB = 12.0
RECORDER_QUEUE_BYTES = 32 * 2**20  # the most the recorder may fall behind by here; past it, it drops (counted)
SLOW_CAPACITY = 32
SLOW_SLEEP_S = 0.002  # ~500 samples/s: far below what --rate max publishes
#: mcl: a scan whose BEV bev dropped has no seed; waiting the default 1 s for it would only slow the drain
MCL_CONFIG = {"seed_wait_s": 0.1}


# ---------------------------------------------------------------- the slow subscriber (a separate process)
def slow_subscriber(argv: list[str]) -> int:
    """Subscribe `hyloc/**` into a bounded queue and sleep per sample taken, until SIGINT; print the counts."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--capacity", type=int, default=SLOW_CAPACITY)
    ap.add_argument("--sleep-s", type=float, default=SLOW_SLEEP_S)
    a = ap.parse_args(argv)
    conn = BusConfig.model_validate({"connect": [os.environ["HYLOC_CONNECT"]]})
    with Bus("slowsub", conn) as bus:  # a liveliness token and @info: `hyloc status` shows its counters
        sub = bus.subscribe(topics.ALL_KEYS, capacity=a.capacity)
        print(f"slowsub: subscribed {topics.ALL_KEYS}, capacity {a.capacity}, {a.sleep_s * 1e3:g} ms per sample",
              flush=True)
        taken = 0
        while not bus.stop.is_set():
            if sub.get(timeout=0.1) is not None:
                taken += 1
                time.sleep(a.sleep_s)
        sub.undeclare()
        left = len(sub.drain())
        t = bus.stats.totals()
        print(f"slowsub: done: in {t['in']}, taken {taken}, left {left}, dropped {sub.dropped}", flush=True)
    return 0


# ---------------------------------------------------------------- memory sampling
class RssSampler:
    """Samples VmRSS of named processes every `period_s` on a thread: samples[name] = [(t_s, MiB), ...]."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.pids: dict[str, int] = {}
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self.t0 = time.monotonic()

    def add(self, name: str, pid: int) -> None:
        self.pids[name] = pid
        self.samples.setdefault(name, [])

    def start(self) -> None:
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            now = time.monotonic() - self.t0
            for name, pid in list(self.pids.items()):
                v = rss_mib(pid)
                if v is not None:
                    self.samples[name].append((now, v))

    def stop(self) -> None:
        self._stop.set()
        if self._t.is_alive():
            self._t.join(5)


def rss_figures(s: list[tuple[float, float]], t_load0: float, t_load1: float) -> dict[str, float]:
    """The RSS figures of one process over the load window [t_load0, t_load1] (s on the sampler's clock)."""
    a = np.array([(t, v) for t, v in s if t_load0 <= t <= t_load1])
    warm = a[a[:, 0] < t_load0 + WARMUP_S, 1]
    after = a[a[:, 0] >= t_load0 + WARMUP_S]
    span = t_load1 - (t_load0 + WARMUP_S)
    mid = after[after[:, 0] < t_load0 + WARMUP_S + span / 3, 1]
    last = after[after[:, 0] >= t_load1 - span / 3, 1]
    return {"warm_peak": float(warm.max()), "after_peak": float(after[:, 1].max()), "mid_mean": float(mid.mean()),
            "last_mean": float(last.mean()), "start": float(a[0, 1]), "end": float(a[-1, 1])}


# ---------------------------------------------------------------- helpers
def published_per_key(root: Path, n: int) -> Counter[str]:
    """Per key, the first `n` items the replayer published: its own timeline (rate max, looped), not built."""
    src = NcltSource(NcltSession.open(root, SESSION))
    out: Counter[str] = Counter()
    for i, s in enumerate(Timeline(src, ReplayTimingConfig(rate=None, loop=True))):
        if i >= n:
            break
        out[s.item.key] += 1
    return out


def info_of(infos: list[dict], service: str) -> dict:
    """The one @info of `service` among the answers."""
    [info] = [i for i in infos if i["service"] == service]
    return info


def counters(infos: list[dict], service: str) -> dict[str, int]:
    return dict(info_of(infos, service)["counters"])


def backlog_peaks(infos: list[dict], service: str) -> dict[str, tuple[int, int]]:
    """Per queue of `service`, the most messages and bytes that ever waited in it (its @info `queued`)."""
    return {k: (q["peak_messages"], q["peak_bytes"]) for k, q in info_of(infos, service)["queued"].items()}


def lost_on(infos: list[dict], service: str) -> dict[str, int]:
    """Messages `service` counted lost on the way, per key (its @info `lost`)."""
    return dict(info_of(infos, service)["lost"])


def status_infos(port: int) -> list[dict]:
    """`hyloc status --json`: what a user sees of the services (their @info)."""
    r = subprocess.run([sys.executable, "-m", "services.cli", "status", "--json", "--window", "1"],
                       env={**{k: v for k, v in os.environ.items() if k != "RUST_LOG"},  # stdout is JSON
                            "HYLOC_CONNECT": f"tcp/127.0.0.1:{port}"}, capture_output=True, text=True,
                       timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return list(json.loads(r.stdout.strip().splitlines()[-1])["infos"])


def wait_quiet(port: int, services: tuple[str, ...], timeout: float = 90.0, still_s: float = 2.0) -> None:
    """Poll the services' @info until their counters stop moving for `still_s` (their queues are drained)."""
    conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
    with Bus("tester", conn, token=False, handle_signals=False) as bus:
        deadline = time.monotonic() + timeout
        last, since = None, time.monotonic()
        while time.monotonic() < deadline:
            infos = bus.service_infos(timeout=1.0)
            snap = sorted((i["service"], tuple(sorted(i["counters"].items()))) for i in infos
                          if i["service"] in services)
            if snap != last:
                last, since = snap, time.monotonic()
            elif len(snap) == len(services) and time.monotonic() - since >= still_s:
                return
            time.sleep(0.3)
    raise AssertionError(f"services still busy after {timeout} s: {last}")


def summary_ints(text: str, pattern: str) -> tuple[int, ...]:
    m = re.search(pattern, text)
    assert m is not None, f"no line matching {pattern!r} in:\n{text[-3000:]}"
    return tuple(int(g) for g in m.groups())


# ---------------------------------------------------------------- the test
@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


def zenoh_warnings(output: str) -> list[str]:
    """The lines of Zenoh's own log (RUST_LOG=warn) at WARN or ERROR in a process's output."""
    plain = (re.sub(r"\x1b\[[0-9;]*m", "", ln) for ln in output.splitlines())  # its log is coloured
    return [ln for ln in plain if "zenoh" in ln and re.search(r"\s(WARN|ERROR)\s", ln)]


def test_rate_max_with_a_slow_subscriber_bounded_memory_and_every_message_accounted(
        tiny: TinySim, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tests.test_gp_serve import created_model
    from tests.test_gp_synth import BEV

    world = NdtMap.load(tiny.map_path).world_id
    images = np.random.default_rng(0).integers(0, 255, (32, BEV.pixels, BEV.pixels), dtype=np.uint8)
    model = created_model(tmp_path / "gp.pt", world, BEV, images)
    (tmp_path / "bev.json").write_text(json.dumps({"bev": json.loads(BEV.model_dump_json())}))
    (tmp_path / "mcl.json").write_text(json.dumps(MCL_CONFIG))
    (tmp_path / "record.json").write_text(json.dumps({"queue_bytes": RECORDER_QUEUE_BYTES}))
    out = tmp_path / "load.mcap"
    port = free_port()
    # every process logs Zenoh's warnings: a transport Zenoh closes under load would lose messages no counter sees
    monkeypatch.setenv("RUST_LOG", "warn")
    rss = RssSampler(RSS_PERIOD_S)
    r = router(port)
    procs: dict[str, Proc] = {}
    try:
        procs["recorder"] = hyloc("record", "-o", str(out), "--config", str(tmp_path / "record.json"), port=port)
        procs["bev"] = hyloc("bev", "--config", str(tmp_path / "bev.json"), port=port)
        procs["gp"] = hyloc("gp", "serve", "--model", str(model), "--map", str(tiny.map_path), port=port,
                            name="gp serve")
        procs["mcl"] = hyloc("mcl", "--map", str(tiny.map_path), "--init", "gp", "--config",
                             str(tmp_path / "mcl.json"), port=port)
        procs["slowsub"] = Proc([sys.executable, "-m", "tests.integration.test_load"],
                                env={"HYLOC_CONNECT": f"tcp/127.0.0.1:{port}"}, name="slowsub")
        for name, ready in (("recorder", "recorder: recording"), ("bev", "bev: "), ("gp", "gp serve: model"),
                            ("mcl", "mcl: init"), ("slowsub", "slowsub: subscribed")):
            procs[name].wait_for(ready, timeout=120)
        rss.add("router", r.p.pid)
        for name, p in procs.items():
            rss.add(name, p.p.pid)
        rss.start()
        time.sleep(1.0)  # every subscription has reached the router before the first message
        rep = hyloc("replay", "nclt", "--data", str(tiny.root), "--session", SESSION, "--rate", "max", "--loop",
                    "--no-progress", port=port)
        procs["replayer"] = rep
        rss.add("replayer", rep.p.pid)
        t_load0 = time.monotonic() - rss.t0
        rep.wait_for("replayer: NCLT", timeout=60)
        time.sleep(LOAD_S)
        assert rep.stop(signal.SIGINT, timeout=30) == 0, rep.output()[-3000:]
        t_load1 = time.monotonic() - rss.t0
        rep_out, rep_bad, rep_skipped, rep_status = summary_ints(
            rep.output(), r"replayer: done: messages in \d+, out (\d+), dropped \d+, bad (\d+); skipped (\d+) "
                          r"corrupt, replay/status (\d+)")
        assert rep_bad == rep_skipped == 0 and rep_out > 0, rep.output()[-2000:]
        wait_quiet(port, ("bev", "gp", "mcl", "recorder", "slowsub"))
        infos = status_infos(port)
        summaries: dict[str, str] = {}
        for name in ("slowsub", "mcl", "gp", "bev", "recorder"):
            assert procs[name].stop(signal.SIGINT, timeout=30) == 0, procs[name].output()[-3000:]
            summaries[name] = procs[name].output()
        rss.stop()
    finally:
        rss.stop()
        for p in procs.values():
            p.kill()
        r.stop()
        warned = {name: zenoh_warnings(p.output()) for name, p in {"router": r, **procs}.items()}
        print(f"zenoh warnings: {json.dumps({k: v[-10:] for k, v in warned.items() if v})}")

    # ---- what was published, per key
    pub = published_per_key(tiny.root, rep_out)
    assert sum(pub.values()) == rep_out
    key = {k: topics.key(k) for k in (topics.LIDAR_POINTS, topics.ODOM, topics.GROUND_TRUTH, topics.REPLAY_STATUS,
                                      topics.BEV, topics.GP_SEED)}
    pub[key[topics.REPLAY_STATUS]] += rep_status
    n_scans, n_odom = pub[key[topics.LIDAR_POINTS]], pub[key[topics.ODOM]]
    assert n_scans > 300, pub  # more than one pass of the session went out
    bev, gp, mcl, rec, slow = (counters(infos, s) for s in ("bev", "gp", "mcl", "recorder", "slowsub"))
    pub[key[topics.BEV]] += bev["out"]
    pub[key[topics.GP_SEED]] += gp["out"]
    lost = {s: lost_on(infos, s) for s in ("bev", "gp", "mcl", "recorder", "slowsub")}  # seq gaps: the bus's loss
    scans_lost = {s: lost[s].get(key[topics.LIDAR_POINTS], 0) for s in ("bev", "mcl")}
    mcl_keys = [topics.key(k) for k in (topics.MCL_POSE, topics.MCL_PARTICLES, topics.TF_MAP_ODOM)]
    total = sum(pub.values()) + mcl["out"]

    got = Counter(m.key for m in read_recording(out))
    missing = {k: pub[k] - got[k] for k in pub}
    missing["mcl/*"] = mcl["out"] - sum(got[k] for k in mcl_keys)
    figs = {name: rss_figures(s, t_load0, t_load1) for name, s in rss.samples.items() if s}
    peaks = {s: backlog_peaks(infos, s) for s in ("bev", "gp", "mcl", "recorder", "slowsub")}
    report = json.dumps({k: {f: round(v, 1) for f, v in d.items()} for k, d in figs.items()})
    print(f"load: {rep_out} items + {rep_status} replay/status in {LOAD_S:g} s: published {dict(pub)} + mcl "
          f"{mcl['out']}; recorded {dict(got)}; missing {missing}; bev {bev}, gp {gp}, mcl {mcl}, recorder {rec}, "
          f"slowsub {slow}; lost on the way {lost}; backlog peaks (messages, bytes) {peaks}; RSS MiB {report}")

    # ---- every message published reaches each subscriber or is counted lost on the way (a gap in its seq: a
    # transport the router closed when the receiver stalled past Zenoh's wait_before_close, test_bus_loss);
    # every scan and BEV received is processed, dropped (counted) or skipped without odometry (counted)
    images, bev_no_odom = summary_ints(summaries["bev"], r"; (\d+) images, \d+ window resets, (\d+) scans without")
    assert bev["in"] + bev["lost"] == n_scans + n_odom and bev["bad"] == 0, bev
    assert bev["out"] == images and images + bev["dropped"] + bev_no_odom + scans_lost["bev"] == n_scans, \
        (bev, images, bev_no_odom)
    seeds, refused = summary_ints(summaries["gp"], r"; (\d+) seeds, (\d+) BEVs refused")
    assert gp["in"] + gp["lost"] == bev["out"] and gp["out"] == seeds and refused == gp["bad"] == 0, gp
    assert seeds + gp["dropped"] == gp["in"], gp
    updates, mcl_no_odom = summary_ints(summaries["mcl"], r"; (\d+) updates .*?, (\d+) scans without odometry")
    assert mcl["in"] + mcl["lost"] == n_scans + n_odom + gp["out"] and mcl["bad"] == 0, mcl
    assert updates + mcl["dropped"] + mcl_no_odom + scans_lost["mcl"] == n_scans, (mcl, updates, mcl_no_odom)
    s_in, s_taken, s_left, s_dropped = summary_ints(
        summaries["slowsub"], r"slowsub: done: in (\d+), taken (\d+), left (\d+), dropped (\d+)")
    assert slow["in"] == s_in and s_in + slow["lost"] == total, (slow, total)
    assert s_taken + s_left + s_dropped == s_in and s_dropped == slow["dropped"] > 0, (slow, s_taken, s_left)

    # ---- the recorder: what it holds per key is what was published; the rest is exactly its dropped count and
    # what the bus lost on the way to it
    r_in, recorded, r_dropped, r_lost = summary_ints(
        summaries["recorder"], r"recorder: done: messages in (\d+), recorded (\d+), dropped (\d+), .*lost (\d+)")
    assert r_in == rec["in"] and r_in + r_lost == total and r_dropped == rec["dropped"], (rec, r_in, total)
    assert r_lost == rec["lost"] == sum(lost["recorder"].values()), (r_lost, rec)
    assert sum(got.values()) == recorded and recorded + r_dropped + r_lost == total, (recorded, r_dropped, total)
    assert all(v >= 0 for v in missing.values()) and sum(missing.values()) == r_dropped + r_lost, (missing, r_dropped)
    assert set(got) <= set(pub) | set(mcl_keys), set(got)

    # ---- memory: bounded after the warm-up, but for what the queues held (measured; the recorder's capped)
    assert max(b for _, b in peaks["recorder"].values()) <= RECORDER_QUEUE_BYTES, peaks
    for name, f in figs.items():
        backlog = sum(b for _, b in peaks.get(name, {}).values()) / 2**20  # at most what all its queues held
        assert f["after_peak"] - f["warm_peak"] <= RSS_GROWTH_BOUND_MIB + backlog, (name, backlog, report)
        assert f["last_mean"] - f["mid_mean"] <= RSS_DRIFT_BOUND_MIB + backlog, (name, backlog, report)


if __name__ == "__main__":
    sys.exit(slow_subscriber(sys.argv[1:]))
