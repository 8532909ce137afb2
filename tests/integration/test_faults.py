"""Faults, each tried on purpose with the real processes (issue 11, DESIGN §5, §6, §9).

- a SIGKILLed recorder: `hyloc recording recover` gives a file that loses at most the last second, measured
  against what the test's own publisher sent (its publish times and counts);
- SIGKILL and restart of `mcl`, `gp serve` and `bev` in the middle of a real-time replay (not lockstep) of
  the tiny world with the committed System 1 model and NDT map: each comes back and resumes output; the
  restarted mcl re-localises from System 1's seeds and says so in its mcl/pose statuses;
- the router stopped and restarted in the middle of a replay, services in peer mode (the default) and in
  client mode (the secured deployment): the time from the restart to traffic through the router again;
- start orders of router, bev, gp and mcl (3 of the 24, covering both orders of every pair: START_ORDERS): the
  same poses in every case;
- a model or map of another world refused at start: exit code 1, one line on stderr naming both worlds.

Every figure is printed as one `faults: {json}` line (run with -s to see them); RELIABILITY.md quotes them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import topics
from common.bus import Bus, BusConfig, wait_for_subscribers
from common.geometry import Pose
from common.messages import BevImage, Message, Odometry, PointCloud, PoseEstimate, PoseSeed, PoseStamped
from common.ndt_map import NdtMap
from common.recording import read_recording
from tests.mcl_fixtures import SIM_TEST, TinySim, make_tiny_sim, sim_available
from tests.support.procs import REPO, Proc, free_port, hyloc, router

pytestmark = pytest.mark.integration

REGRESSION = REPO / "recordings" / "regression"
MODEL = REGRESSION / "tiny_gp.pt"  # System 1 of the tiny world, trained on SESSION (recordings/regression/*.json)
MAP = REGRESSION / "tiny_map.npz"
SESSION = SIM_TEST[0]
SUCCESS_M = 0.75  # DESIGN §7: a pose within 0.75 m of the truth
#: Zenoh retries a lost connect endpoint after 1 s, doubling up to 4 s by default; this retries every 0.25-1 s
FAST_RETRY = "connect/retry:{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}"
SEED_WAIT_S = 1.0  # mcl's default seed_wait_s (services/mcl/node_config.py)
#: 3 of the 24 orders of router/bev/gp/mcl (each costs 10-30 s of process starts): a permutation and its reverse
#: start every pair in both orders (a subscriber before and after its publisher, each service before and after the
#: router), and the third starts the pipeline upstream first with the router last
START_ORDERS: tuple[tuple[str, ...], ...] = (("router", "bev", "gp", "mcl"), ("mcl", "gp", "bev", "router"),
                                             ("bev", "gp", "mcl", "router"))
READY = {"bev": "bev: ", "gp": "gp serve: model", "mcl": "mcl: init"}
DECODERS: dict[str, Callable[[bytes], Message]] = {
    topics.BEV: BevImage.decode, topics.GP_SEED: PoseSeed.decode, topics.MCL_POSE: PoseEstimate.decode,
    topics.GROUND_TRUTH: PoseStamped.decode}


def report(**figures: Any) -> None:
    print("faults: " + json.dumps(figures, sort_keys=True), flush=True)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    if not sim_available():
        pytest.skip("hyloc sim is not installed")
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")  # shared with the other mcl tests


@pytest.fixture(scope="module")
def bev_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`hyloc bev --config` of the committed model's BEV geometry (its sidecar says which)."""
    geometry = json.loads((REGRESSION / "tiny_gp_kidnap.json").read_text())["model"]["bev_config"]
    p = tmp_path_factory.mktemp("faults") / "bev.json"
    p.write_text(json.dumps({"bev": geometry}))
    return p


# ---------------------------------------------------------------------- the pipeline and the test's tap
@dataclasses.dataclass
class Pipeline:
    """router, bev, gp serve and mcl --init gp on a private port, started, killed and restarted by name."""

    tiny: TinySim
    bev_config: Path
    mode: str = "peer"
    cfg: tuple[str, ...] = ()  # --cfg KEY:VALUE for every process (the router too)
    mcl_config: Path | None = None
    port: int = dataclasses.field(default_factory=free_port)
    procs: dict[str, Proc] = dataclasses.field(default_factory=dict)
    gone: list[Proc] = dataclasses.field(default_factory=list)  # killed ones, for the final clean-up

    def start(self, name: str) -> Proc:
        """Start `name` and wait for its ready line (printed once its bus session is open)."""
        return self.start_all(name)[0]

    def start_all(self, *names: str) -> list[Proc]:
        """Start the services `names` at once (the router first, if named), then wait for each one's ready line."""
        if "router" in names:
            self.procs["router"] = router(self.port)  # waits for "router: listening"
        mode = ["--mode", self.mode, *self.bus_cfg()]
        args = {"bev": ["bev", *mode, "--config", str(self.bev_config)],
                "gp": ["gp", "serve", *mode, "--model", str(MODEL), "--map", str(MAP)],
                "mcl": ["mcl", *mode, "--map", str(MAP), "--init", "gp",
                        *(["--config", str(self.mcl_config)] if self.mcl_config else [])]}
        for name in names:
            if name != "router":
                self.procs[name] = hyloc(*args[name], port=self.port, name=name)
        for name in names:
            if name != "router":
                self.procs[name].wait_for(READY[name], timeout=120)
        return [self.procs[n] for n in names]

    def bus_cfg(self) -> list[str]:
        return [a for c in self.cfg for a in ("--cfg", c)]

    def replay(self, *args: str) -> Proc:
        p = hyloc("replay", "nclt", "--mode", self.mode, *self.bus_cfg(), "--data", str(self.tiny.root),
                  "--session", SESSION, "--no-progress", *args, port=self.port, name="replay")
        self.procs["replay"] = p
        return p

    def kill(self, name: str) -> None:
        p = self.procs.pop(name)
        p.p.send_signal(signal.SIGKILL)
        p.p.wait(10)
        self.gone.append(p)

    def stop(self, name: str, sig: int = signal.SIGINT) -> Proc:
        p = self.procs.pop(name)
        assert p.stop(sig, timeout=15) == 0, f"{name}: {p.output()[-3000:]}"
        self.gone.append(p)
        return p

    def stop_all(self) -> dict[str, str]:
        """SIGINT to each (the router last), every exit code 0; returns each one's output."""
        out = {}
        for name in [n for n in self.procs if n != "router"] + ["router"] * ("router" in self.procs):
            out[name] = self.stop(name).output()
        return out

    def cleanup(self) -> None:
        for p in [*self.procs.values(), *self.gone]:
            p.kill()


class Tap:
    """The test's own bus session: every bev, gp/seed, mcl/pose and ground_truth message with its receive time."""

    def __init__(self, port: int, mode: str = "peer", zenoh_cfg: Sequence[str] = ()) -> None:
        cfg = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"], "mode": mode, "cfg": list(zenoh_cfg),
                                        **({"listen": []} if mode == "client" else {})})
        self.bus = Bus("tester", cfg, token=False, handle_signals=False)
        self.subs = {k: self.bus.subscribe(self.bus.key(k), capacity=100_000) for k in DECODERS}
        self.got: dict[str, list[tuple[int, Any]]] = {k: [] for k in DECODERS}

    def poll(self) -> None:
        for k, sub in self.subs.items():
            self.got[k] += [(rec.recv_ns, DECODERS[k](rec.payload)) for rec in sub.drain()]

    def wait(self, what: str, cond: Callable[[], bool], timeout: float, *procs: Proc) -> float:
        """Poll until cond() holds; returns the wall time it took. AssertionError (with the processes' output)
        if it does not hold within `timeout` s."""
        t0 = time.monotonic()
        while True:
            self.poll()
            if cond():
                return time.monotonic() - t0
            if time.monotonic() - t0 > timeout:
                tails = "\n".join(f"--- {p.name}:\n{p.output()[-1500:]}" for p in procs)
                raise AssertionError(f"not within {timeout} s: {what}; got "
                                     f"{ {k: len(v) for k, v in self.got.items()} }\n{tails}")
            time.sleep(0.05)

    def runs(self, key: str) -> list[list[tuple[int, Any]]]:
        """The messages of `key` split by publisher instance: a restarted publisher's seq starts at 0 again."""
        out: list[list[tuple[int, Any]]] = []
        for item in self.got[key]:
            if not out or item[1].seq <= out[-1][-1][1].seq:
                out.append([])
            out[-1].append(item)
        return out

    def run(self, key: str, i: int) -> list[tuple[int, Any]]:
        """The messages of the i-th instance of the publisher of `key` ([] while there is none)."""
        runs = self.runs(key)
        return runs[i] if len(runs) > i else []

    def after(self, key: str, t_ns: int) -> list[Any]:
        return [m for t, m in self.got[key] if t >= t_ns]

    def scans_between(self, t0_ns: int, t1_ns: int) -> dict[int, int]:
        """Scan stamp -> receive time of the scans played in [t0_ns, t1_ns) (their ground truth goes just before)."""
        return {m.stamp_ns: t for t, m in self.got[topics.GROUND_TRUTH] if t0_ns <= t < t1_ns}

    def pose_lags_s(self, scans: dict[int, int]) -> list[float]:
        """For each of `scans`, its pose's receive time minus the scan's (inf: no pose for it)."""
        posed = {m.source_stamp_ns: t for t, m in self.got[topics.MCL_POSE]}
        return [(posed[s] - t) / 1e9 if s in posed else float("inf") for s, t in scans.items()]

    def truth_error_m(self, pose: PoseEstimate) -> float:
        truth = {m.stamp_ns: m.T_map_base.position for _, m in self.got[topics.GROUND_TRUTH]}
        assert pose.T_map_base is not None and pose.source_stamp_ns in truth
        return float(np.linalg.norm(pose.T_map_base.position - truth[pose.source_stamp_ns]))

    def close(self) -> None:
        self.bus.close()


def statuses(poses: Sequence[PoseEstimate]) -> list[str]:
    """Runs of equal statuses, e.g. ['converging', 'localised']."""
    out: list[str] = []
    for p in poses:
        if not out or out[-1] != p.status:
            out.append(p.status)
    return out


def localised_in(run: Sequence[tuple[int, Any]]) -> bool:
    return any(m.status == "localised" for _, m in run)


# ---------------------------------------------------------------------- recorder
def test_sigkilled_recorder_recovers_all_but_the_last_second(tmp_path: Path) -> None:
    """The test publishes odometry at 100 Hz and 20,000-point scans at 10 Hz (BLOCK, like the replayer) to a
    recorder, SIGKILLs it after 4 s, recovers the file and compares it with what it published: every message
    published more than 1 s before the kill is there, byte-identical, in order; what is missing is a tail."""
    port = free_port()
    r = router(port)
    broken, fixed = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    rec = hyloc("record", "-o", str(broken), port=port)
    sent: dict[str, list[tuple[int, bytes]]] = {}  # key -> (publish wall time ns, payload) in order
    rng = np.random.default_rng(0)
    try:
        rec.wait_for("recorder: recording", timeout=60)
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        with Bus("tester", conn, token=False, handle_signals=False) as bus:
            pubs = {k: bus.publisher(bus.key(k), block=True) for k in (topics.ODOM, topics.LIDAR_POINTS)}
            assert wait_for_subscribers(bus, bus.key(topics.LIDAR_POINTS), 30), "the recorder is not subscribed"
            t0 = time.monotonic()
            i = 0
            while time.monotonic() - t0 < 4.0:
                stamp = 1_329_000_000_000_000_000 + i * 10_000_000
                msgs: list[tuple[str, Message]] = [(topics.ODOM, Odometry(
                    stamp_ns=stamp, T_odom_base=Pose.from_matrix(np.eye(4)), covariance=None))]
                if i % 10 == 0:
                    pts = rng.normal(0, 20, (20_000, 3)).astype(np.float32)
                    msgs.append((topics.LIDAR_POINTS, PointCloud(
                        stamp_ns=stamp, points=pts, intensity=np.zeros(20_000, np.uint8),
                        ring=np.zeros(20_000, np.uint8))))
                for k, m in msgs:
                    seq = pubs[k].seq
                    t_pub = time.time_ns()
                    pubs[k].publish(m)
                    sent.setdefault(bus.key(k), []).append((t_pub, dataclasses.replace(m, seq=seq).encode()))
                i += 1
                time.sleep(max(0.0, t0 + i * 0.01 - time.monotonic()))
            killed_ns = time.time_ns()
            rec.p.send_signal(signal.SIGKILL)  # no chance to finish the file
            rec.p.wait(10)
    finally:
        rec.kill()
        r.stop()
    fix = subprocess.run([sys.executable, "-m", "services.cli", "recording", "recover", str(broken), str(fixed)],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert fix.returncode == 0 and "recovered" in fix.stdout, fix.stdout + fix.stderr
    got: dict[str, list[bytes]] = {}
    last_log_ns = 0
    for r_ in read_recording(fixed):
        got.setdefault(r_.key, []).append(r_.payload)
        last_log_ns = max(last_log_ns, r_.log_time_ns)
    assert got, f"nothing recovered: {fix.stdout}"
    published = sum(len(v) for v in sent.values())
    recovered = sum(len(v) for v in got.values())
    for key, items in sent.items():
        have = got.get(key, [])
        assert have == [p for _, p in items[:len(have)]], f"{key}: the recovered ones are not a prefix of those sent"
        missing = items[len(have):]
        assert all(t >= killed_ns - 1_000_000_000 for t, _ in missing), (
            f"{key}: {sum(t < killed_ns - 1_000_000_000 for t, _ in missing)} messages published more than 1 s "
            "before the kill are missing")
    tail_s = (killed_ns - last_log_ns) / 1e9
    lost_times = [t for k, items in sent.items() for t, _ in items[len(got.get(k, [])):]]
    lost_span_s = (killed_ns - min(lost_times)) / 1e9 if lost_times else 0.0
    report(test="recorder_sigkill", published=published, recovered=recovered, lost=published - recovered,
           lost_pct=round(100 * (published - recovered) / published, 2), last_log_time_before_kill_s=round(tail_s, 3),
           oldest_lost_published_before_kill_s=round(lost_span_s, 3), recover=fix.stdout.strip())
    assert tail_s <= 1.0, f"the recovered file ends {tail_s:.2f} s before the kill"


# ---------------------------------------------------------------------- kill and restart mcl, gp, bev
def test_mcl_gp_and_bev_sigkilled_mid_replay_come_back(tiny: TinySim, bev_config: Path) -> None:
    """A real-time replay (not lockstep) through bev -> gp -> mcl --init gp; once mcl is localised it is
    SIGKILLed and restarted, then gp serve, then bev. Each new instance publishes again (its seq starts at 0);
    the new mcl starts without a pose (initialising or converging from its first seed), re-localises from
    System 1's seeds (--init gp has no other source of particles) and its localised poses are within 0.75 m of
    the truth; the pipeline downstream of each restarted service goes on."""
    pipe = Pipeline(tiny, bev_config)
    tap: Tap | None = None
    fig: dict[str, Any] = {"test": "kill_restart", "rate": 1.0}
    try:
        pipe.start_all("router", "bev", "gp", "mcl")
        tap = Tap(pipe.port)
        time.sleep(0.5)  # the tap's subscriptions reach the others
        pipe.replay("--rate", "1")
        procs = lambda: [*pipe.procs.values(), *pipe.gone]  # noqa: E731
        tap.wait("mcl localised", lambda: localised_in(tap.run(topics.MCL_POSE, 0)), 90, *procs())

        # mcl: kill, restart, re-localise from System 1
        pipe.kill("mcl")
        t_kill = time.time_ns()
        pipe.start("mcl")
        t_up = time.time_ns()
        fig["mcl_restart_to_ready_s"] = round((t_up - t_kill) / 1e9, 2)
        tap.wait("the restarted mcl localised", lambda: len(tap.runs(topics.MCL_POSE)) == 2
                 and localised_in(tap.runs(topics.MCL_POSE)[1]), 90, *procs())
        new = [m for _, m in tap.runs(topics.MCL_POSE)[1]]
        first_loc = next(i for i, m in enumerate(new) if m.status == "localised")
        assert new[0].status in ("initialising", "converging"), statuses(new)
        assert all((m.T_map_base is None) == (m.status == "initialising") for m in new)
        assert statuses(new[:first_loc + 1])[-1] == "localised" and "lost" not in statuses(new[:first_loc + 1])
        t_first, t_loc = tap.runs(topics.MCL_POSE)[1][0][0], tap.runs(topics.MCL_POSE)[1][first_loc][0]
        seeds_of_new = {m.source_stamp_ns for m in tap.after(topics.GP_SEED, t_kill)}
        assert {m.source_stamp_ns for m in new[:first_loc + 1]} <= seeds_of_new | {new[0].source_stamp_ns}
        errors = [tap.truth_error_m(m) for m in new[first_loc:] if m.status == "localised"]
        assert max(errors) < SUCCESS_M, errors
        fig.update(mcl_kill_to_first_pose_s=round((t_first - t_kill) / 1e9, 2),
                   mcl_kill_to_localised_s=round((t_loc - t_kill) / 1e9, 2), mcl_updates_to_localised=first_loc + 1,
                   mcl_statuses_after_restart=statuses(new), mcl_localised_max_error_m=round(max(errors), 3))

        # gp serve: kill, restart; seeds come again and mcl goes on
        pipe.kill("gp")
        t_kill = time.time_ns()
        pipe.start("gp")
        tap.wait("seeds of the restarted gp, and poses after them",
                 lambda: len(tap.runs(topics.GP_SEED)) == 2 and len(tap.runs(topics.GP_SEED)[1]) >= 10
                 and len(tap.after(topics.MCL_POSE, tap.runs(topics.GP_SEED)[1][0][0])) >= 10, 90, *procs())
        seeds = tap.runs(topics.GP_SEED)
        outages = {"gp": tap.scans_between(t_kill, seeds[1][0][0])}
        fig["gp_kill_to_first_seed_s"] = round((seeds[1][0][0] - t_kill) / 1e9, 2)

        # bev: kill, restart; BEVs come again (a new window), seeds and poses after them
        pipe.kill("bev")
        t_kill = time.time_ns()
        pipe.start("bev")
        def seeded_from_new_bevs() -> int:
            return len({m.source_stamp_ns for _, m in tap.run(topics.BEV, 1)}
                       & {m.source_stamp_ns for _, m in tap.got[topics.GP_SEED]})

        tap.wait("BEVs of the restarted bev, seeds of them and localised poses after them",
                 lambda: seeded_from_new_bevs() >= 10
                 and len([m for m in tap.after(topics.MCL_POSE, tap.run(topics.BEV, 1)[0][0])
                          if m.status == "localised"]) >= 10, 90, *procs())
        bevs = tap.runs(topics.BEV)
        assert bevs[1][0][1].n_scans == 1, "a restarted bev starts a new window"
        outages["bev"] = tap.scans_between(t_kill, bevs[1][0][0])
        fig.update(bev_kill_to_first_bev_s=round((bevs[1][0][0] - t_kill) / 1e9, 2))

        # while System 1 was down mcl went on with every scan (odometry only), keeping up with real time: the
        # scans of the outage are not held up waiting for seeds that cannot come
        played = {s for o in outages.values() for s in o}
        tap.wait("poses for the scans of the gp and bev outages",
                 lambda: played <= {m.source_stamp_ns for _, m in tap.got[topics.MCL_POSE]}, 60, *procs())
        for name, scans in outages.items():
            lags = tap.pose_lags_s(scans)
            during = [m for _, m in tap.got[topics.MCL_POSE] if m.source_stamp_ns in scans]
            fig[f"{name}_outage"] = {"scans": len(scans), "max_pose_lag_s": round(max(lags), 2),
                                     "median_pose_lag_s": round(float(np.median(lags)), 2),
                                     "mcl_statuses": statuses(during)}
        for name, scans in outages.items():
            assert max(tap.pose_lags_s(scans)) < SEED_WAIT_S + 1.5, (name, fig[f"{name}_outage"])

        # the restarted bev's first windows hold few scans, so System 1's first seeds after it are poor and the
        # agreement test may drop the lock for a moment (a lost or converging among the last 5 in 3 of 6 runs on
        # a quiet machine): the filter must be localised again, 5 poses in a row, while the replay goes on — not
        # at whatever instant this line happens to run
        def last_five() -> list[Any]:
            return [m for _, m in tap.runs(topics.MCL_POSE)[-1][-5:]]

        tap.wait("the last 5 poses localised again", lambda: all(m.status == "localised" for m in last_five()), 40,
                 *procs())
        final = last_five()
        assert all(m.status == "localised" for m in final), statuses(final)
        fig["final_error_m"] = round(max(tap.truth_error_m(m) for m in final), 3)
        out = pipe.stop_all()
        for name in ("bev", "gp", "mcl"):
            assert "bad 0" in out[name] and "dropped 0" in out[name], out[name][-1500:]
    finally:
        report(**fig)  # also the figures so far of a failed run
        if tap is not None:
            tap.close()
        pipe.cleanup()


# ---------------------------------------------------------------------- router stop and restart
@pytest.mark.parametrize(("mode", "cfg"), [("peer", ()), ("client", ()), ("client", (FAST_RETRY,))],
                         ids=["peer", "client", "client-fast-retry"])
def test_router_stopped_and_restarted_traffic_resumes(tiny: TinySim, bev_config: Path, mode: str,
                                                      cfg: tuple[str, ...]) -> None:
    """The router is stopped (SIGINT) for 3 s in the middle of a replay and started again on the same port.
    Peer mode: the services' direct peer links carry on; a client-mode tap (which only has the router) gets
    poses again. Client mode (every service through the router): everything stops and resumes; with FAST_RETRY
    the clients retry sooner. Measured: the time from the new router's `listening` to the first pose through it
    and to every service's liveliness."""
    pipe = Pipeline(tiny, bev_config, mode=mode, cfg=cfg)
    taps: list[Tap] = []
    try:
        pipe.start_all("router", "bev", "gp", "mcl")
        peer, client = Tap(pipe.port, mode, cfg), Tap(pipe.port, "client", cfg)
        taps += [peer, client]
        time.sleep(0.5)
        pipe.replay("--rate", "1")
        procs = lambda: [*pipe.procs.values(), *pipe.gone]  # noqa: E731
        client.wait("poses through the router", lambda: len(client.got[topics.MCL_POSE]) >= 10, 90, *procs())
        pipe.stop("router")
        t_down = time.time_ns()
        time.sleep(3.0)
        t_up = time.time_ns()
        pipe.start("router")
        t_listening = time.time_ns()
        client.wait("a pose through the restarted router",
                    lambda: len(client.after(topics.MCL_POSE, t_listening)) >= 1, 60, *procs())
        t_first = min(t for t, _ in client.got[topics.MCL_POSE] if t >= t_listening)
        alive_s = None
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            services = {s for _, s in client.bus.alive_services(timeout=0.5)}
            if {"bev", "gp", "mcl", "router"} <= services:
                alive_s = (time.time_ns() - t_listening) / 1e9
                break
        assert alive_s is not None, f"services seen through the restarted router: {services}"
        peer.wait("poses after the restart", lambda: len(peer.after(topics.MCL_POSE, t_listening)) >= 10, 60,
                  *procs())
        during = [m for t, m in peer.got[topics.MCL_POSE] if t_down <= t < t_listening]
        after = peer.after(topics.MCL_POSE, t_listening)
        assert after[-1].T_map_base is not None
        if mode == "peer":  # the mesh of direct peer links does not need the router once it is formed
            assert len(during) >= 5, f"{len(during)} poses while the router was down"
        pipe.stop_all()
        report(test="router_restart", mode=mode, cfg=list(cfg), down_s=round((t_up - t_down) / 1e9, 2),
               router_start_to_listening_s=round((t_listening - t_up) / 1e9, 2),
               listening_to_first_pose_through_router_s=round((t_first - t_listening) / 1e9, 2),
               listening_to_all_alive_s=round(alive_s, 2),
               poses_while_down_peer_tap=len(during), statuses_after=statuses(after))
    finally:
        for t in taps:
            t.close()
        pipe.cleanup()


# ---------------------------------------------------------------------- start orders
def poses_in_order(order: Sequence[str], tiny: TinySim, bev_config: Path,
                   mcl_cfg: Path) -> tuple[list[PoseEstimate], float]:
    """Start the four in `order` (each after the previous one's ready line), wait until every one's liveliness
    is seen, replay 30 scans under --lockstep; the poses, and the seconds from the last start to all seen."""
    pipe = Pipeline(tiny, bev_config, mcl_config=mcl_cfg)
    tap: Tap | None = None
    try:
        for name in order:
            pipe.start(name)
        tap = Tap(pipe.port)
        t1 = time.monotonic()
        while {s for _, s in tap.bus.alive_services(timeout=0.5)} < {"bev", "gp", "mcl", "router"}:
            assert time.monotonic() - t1 < 60, f"{order}: services do not see each other"
        seen_s = time.monotonic() - t1
        rep = pipe.replay("--end", "6", "--lockstep", "--lockstep-timeout", "30")
        assert rep.wait(180) == 0, rep.output()[-3000:]
        got = tap.got
        tap.wait("every scan's pose", lambda: len(got[topics.MCL_POSE]) >= 30, 30, *pipe.procs.values())
        assert "lockstep timeouts 0" in rep.output(), rep.output()[-2000:]
        pipe.stop_all()
        return [m for _, m in got[topics.MCL_POSE]], seen_s
    finally:
        if tap is not None:
            tap.close()
        pipe.cleanup()


def test_every_start_order_gives_the_same_poses(tiny: TinySim, bev_config: Path, tmp_path: Path) -> None:
    """For each of START_ORDERS, the pipeline started in that order replays 30 scans under --lockstep (generous
    seed and odometry waits, so pairing is exact): one pose per scan, `localised` reached, and the same statuses
    and poses (within 1 mm) in every order."""
    mcl_cfg = tmp_path / "mcl.json"
    mcl_cfg.write_text(json.dumps({"seed_wait_s": 5.0, "odom_wait_s": 5.0}))
    results: dict[tuple[str, ...], list[PoseEstimate]] = {}
    timings: dict[str, float] = {}
    discovery: dict[str, float] = {}
    for order in START_ORDERS:
        t0 = time.monotonic()
        results[order], seen_s = poses_in_order(order, tiny, bev_config, mcl_cfg)
        timings["->".join(order)] = round(time.monotonic() - t0, 1)
        discovery["->".join(order)] = round(seen_s, 2)
    ref_order, ref = next(iter(results.items()))
    assert "localised" in statuses(ref), statuses(ref)
    for order, poses in results.items():
        assert [p.source_stamp_ns for p in poses] == [p.source_stamp_ns for p in ref], order
        assert [p.status for p in poses] == [p.status for p in ref], (order, statuses(poses), statuses(ref))
        for p, q in zip(poses, ref, strict=True):
            if q.T_map_base is None:
                assert p.T_map_base is None, order
                continue
            assert p.T_map_base is not None
            assert float(np.linalg.norm(p.T_map_base.position - q.T_map_base.position)) < 1e-3, (order, ref_order)
    report(test="start_orders", orders=["->".join(o) for o in results], scans=len(ref), statuses=statuses(ref),
           seconds_per_order=timings, last_start_to_all_alive_s=discovery)


# ---------------------------------------------------------------------- another world
def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "HYLOC_CONNECT": f"tcp/127.0.0.1:{free_port()}"})


def assert_one_line_refusal(r: subprocess.CompletedProcess[str], *worlds: str) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("hyloc: error: ") and all(w in lines[0] for w in worlds), lines[0]
    return lines[0]


def test_a_map_or_model_of_another_world_is_refused_at_start(tmp_path: Path) -> None:
    tiny_world = NdtMap.load(MAP).world_id
    other = "elsewhere:0123456789abcdef"
    other_map = NdtMap.load(MAP)
    other_map = dataclasses.replace(other_map, world_id=other)
    other_map.save(tmp_path / "other_map.npz")
    mcl = run_cli("mcl", "--map", str(tmp_path / "other_map.npz"), "--expect-world", tiny_world, "--init", "gp")
    mcl_line = assert_one_line_refusal(mcl, tiny_world, other)

    from tests.test_gp_serve import created_model  # torch: only for this test
    from tests.test_gp_synth import BEV
    images = np.random.default_rng(0).integers(0, 255, (16, BEV.pixels, BEV.pixels), dtype=np.uint8)
    model = created_model(tmp_path / "other_gp.pt", other, BEV, images)
    gp = run_cli("gp", "serve", "--model", str(model), "--map", str(MAP))
    gp_line = assert_one_line_refusal(gp, tiny_world, other)
    report(test="other_world", mcl_stderr=mcl_line, gp_stderr=gp_line)
