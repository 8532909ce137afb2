"""Run the demo: simulate a campus, start the services on a private loopback bus, replay a test
session through them, record everything, and report."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.messages import PoseEstimate, PoseStamped
from common.recording import read_recording, recording_summary
from services.demo.core import DemoConfig, DemoError, LocalisationReport, last_line, localisation_report, plan


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Services:
    """Child processes of the demo, stopped with SIGINT (like Ctrl-C) in reverse order."""

    def __init__(self, port: int, log_dir: Path) -> None:
        self.port = port
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen[bytes], Path]] = []

    def cmd(self, *args: str, module: str = "services.cli") -> list[str]:
        return [sys.executable, "-m", module, *args]

    def env(self) -> dict[str, str]:
        e = dict(os.environ)
        e["HYLOC_CONNECT"] = f"tcp/127.0.0.1:{self.port}"
        e["PYTHONUNBUFFERED"] = "1"
        return e

    def start(self, name: str, *args: str, wait_for: str | None = None, timeout: float = 30.0,
              module: str = "services.cli") -> None:
        log = self.log_dir / f"{name}.log"
        f = open(log, "wb")  # noqa: SIM115 - owned by the child for its lifetime
        p = subprocess.Popen(self.cmd(*args, module=module), stdout=f, stderr=subprocess.STDOUT, env=self.env())
        self.procs.append((name, p, log))
        if wait_for:
            deadline = time.monotonic() + timeout
            while wait_for not in log.read_text(errors="replace"):
                if p.poll() is not None or time.monotonic() > deadline:
                    why = f"exited with code {p.returncode}" if p.poll() is not None else \
                        f"not up after {timeout:.0f} s"
                    raise DemoError(f"{name} did not start ({why}): {last_line(log.read_text(errors='replace'))} "
                                    f"(log: {log})")
                time.sleep(0.1)
        print(f"  started {name:<9} -> {log}", flush=True)

    def run(self, name: str, *args: str, timeout: float = 3600.0) -> str:
        """Run a command to completion in the foreground (its output streams to the terminal)."""
        p = subprocess.Popen(self.cmd(*args), env=self.env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        out, err = bytearray(), bytearray()

        def tee() -> None:  # stderr (progress bars, the error line) still reaches the terminal; keep its end
            assert p.stderr is not None
            fd = p.stderr.fileno()
            for chunk in iter(lambda: os.read(fd, 4096), b""):
                sys.stderr.buffer.write(chunk)
                sys.stderr.buffer.flush()
                err[:] = err[-4096:] + chunk

        def collect() -> None:
            assert p.stdout is not None
            out.extend(p.stdout.read())

        readers = [threading.Thread(target=f, daemon=True) for f in (tee, collect)]
        for t in readers:
            t.start()
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired as e:
            p.kill()
            raise DemoError(f"{name} did not finish within {timeout:.0f} s") from e
        for t in readers:
            t.join(5)
        text = out.decode(errors="replace")
        if p.returncode != 0:
            raise DemoError(f"{name} failed with exit code {p.returncode}: "
                            f"{last_line(err.decode(errors='replace') or text)}")
        return text

    def stop_all(self) -> None:
        """Stop every child; one that had already exited non-zero on its own is a DemoError (after all
        the others are stopped)."""
        failed: list[str] = []
        for name, p, log in reversed(self.procs):
            if p.poll() is not None and p.returncode != 0:
                failed.append(f"{name} exited with code {p.returncode}: {last_line(log.read_text(errors='replace'))} "
                              f"(log: {log})")
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
            last = [ln for ln in log.read_text(errors="replace").splitlines() if "done:" in ln]
            if last:
                print(f"  {last[-1]}", flush=True)
        self.procs.clear()
        if failed:
            raise DemoError("; ".join(failed))


def report_localisation(recording: Path, png: Path) -> LocalisationReport:
    """Errors of the recorded mcl/pose against the recorded ground truth, and a PNG of them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    est, gt = [], []
    for m in read_recording(recording):
        if m.key.endswith("/mcl/pose"):
            est.append(PoseEstimate.decode(m.payload))
        elif m.key.endswith("/ground_truth"):
            gt.append(PoseStamped.decode(m.payload))
    rep = localisation_report(est, gt)
    by_stamp = {e.source_stamp_ns: e for e in est}
    gxy = np.array([g.T_map_base.position[:2] for g in gt])
    exy = np.array([T.position[:2] for t in rep.stamps_ns if (T := by_stamp[t].T_map_base) is not None])
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 5.5))
    a.plot(gxy[:, 0], gxy[:, 1], "k-", lw=2, label="ground truth")
    if len(exy):
        a.plot(exy[:, 0], exy[:, 1], ".", ms=3, color="tab:red", label="mcl/pose")
    a.set_aspect("equal")
    a.set_xlabel("x (m, map)")
    a.set_ylabel("y (m, map)")
    a.legend()
    a.set_title("trajectory")
    t = (np.array(rep.stamps_ns) - rep.stamps_ns[0]) / 1e9 if rep.stamps_ns else np.zeros(0)
    b.semilogy(t, rep.error_m, "-", color="tab:red")
    b.axhline(0.75, ls="--", color="grey", label="success: 0.75 m")
    b.set_xlabel("sensor time since start (s)")
    b.set_ylabel("position error (m)")
    b.set_title("System 2 error against ground truth")
    b.legend()
    import textwrap
    fig.suptitle("\n".join(textwrap.wrap(rep.summary(), 140)), fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return rep


def run_demo(cfg: DemoConfig, available: set[str]) -> int:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    (out / "effective_config.json").write_text(cfg.model_dump_json(indent=2))
    p = plan(available)
    print("hyloc demo: " + " -> ".join(p.steps), flush=True)
    if p.missing:
        print("  not built yet (later issues), so the demo stops short of them:", flush=True)
        for m in p.missing:
            print(f"    - {m}", flush=True)

    data = out / "nclt"
    svc = Services(_free_port(), out / "logs")
    t0 = time.monotonic()
    world = data / "sim_world.json"
    if world.is_file() and json.loads(world.read_text()).get("seed") == cfg.seed \
            and json.loads(world.read_text()).get("preset") == cfg.preset:
        print(f"[1] simulated campus already in {data} (delete it to regenerate)", flush=True)
    else:
        print(f"[1] simulating the '{cfg.preset}' campus (16 NCLT sessions) into {data}", flush=True)
        svc.run("sim", "sim", "--preset", cfg.preset, "--out", str(data), "--seed", str(cfg.seed))
    print(f"    map of the world and routes: {data / 'sim_map.png'}", flush=True)

    has_mcl = {"map", "mcl"} <= available
    map_path = out / "ndt_map.npz"
    if has_mcl:
        if map_path.is_file() and map_path.stat().st_mtime > world.stat().st_mtime:
            print(f"[2] NDT map already in {map_path}", flush=True)
        else:
            print(f"[2] building the NDT map of the 8 training sessions -> {map_path}", flush=True)
            svc.run("map", "map", "build", "--data", str(data), "-o", str(map_path))
        print(f"    top view of the map: {map_path.with_suffix('.png')}", flush=True)

    recording = out / "demo.mcap"
    print(f"[3] services on a private bus tcp/127.0.0.1:{svc.port} "
          f"(watch: hyloc status --connect tcp/127.0.0.1:{svc.port} --watch)", flush=True)
    try:
        svc.start("router", "router", "--listen", f"tcp/127.0.0.1:{svc.port}", wait_for="router: listening")
        svc.start("recorder", "record", "-o", str(recording), wait_for="recorder: recording")
        replay_args = ["replay", "nclt", "--data", str(data), "--session", cfg.session, "--end", str(cfg.duration_s)]
        if has_mcl:
            from common.ndt_map import NdtMap
            wid = NdtMap.load(map_path).world_id
            svc.start("mcl", "mcl", "--map", str(map_path), "--init", "fixed", wait_for="mcl: init", timeout=120)
            # System 1 (bev + gp) is a later issue: until then seeds are ground truth + 10 m noise
            svc.start("gt_seeder", "--world-id", wid, wait_for="gt_seeder:", module="services.demo.gt_seeder")
            replay_args.append("--lockstep")
            how = "in lockstep with the filter"
        else:
            replay_args += ["--rate", "max" if cfg.rate is None else str(cfg.rate)]
            how = f"at rate {cfg.rate or 'max'}"
        print(f"[4] replaying {cfg.duration_s:.0f} s of test session {cfg.session} {how}", flush=True)
        replay_log = out / "logs" / "replayer.err.log"
        with open(replay_log, "wb") as err:  # the replayer's stdout (its summary) goes to the terminal
            replay = subprocess.Popen(svc.cmd(*replay_args), env=svc.env(), stderr=err)
            time.sleep(3.0)
            print("[5] hyloc status while replaying:", flush=True)
            print(svc.run("status", "status", "--window", "1.5"), flush=True)
            replay.wait()
        if replay.returncode != 0:
            raise DemoError(f"replayer failed with exit code {replay.returncode}: "
                            f"{last_line(replay_log.read_text(errors='replace'))} (log: {replay_log})")
        time.sleep(0.5)
    finally:
        print("[6] stopping services", flush=True)
        svc.stop_all()
    s = recording_summary(recording)
    print(f"[7] recording {recording}: {s['message_count']} messages", flush=True)
    for k, n in sorted(s["per_topic"].items()):
        print(f"      {k}: {n}", flush=True)
    if has_mcl:
        report = report_localisation(recording, out / "localisation.png")
        (out / "localisation.json").write_text(json.dumps(report.figures(), indent=2) + "\n")
        print(f"[8] System 2 against ground truth: {report.summary()}", flush=True)
        print(f"    plot: {out / 'localisation.png'}, figures: {out / 'localisation.json'}", flush=True)
    print(f"hyloc demo: done in {time.monotonic() - t0:.0f} s. Replay it with: "
          f"hyloc replay mcap {recording}", flush=True)
    return 0
