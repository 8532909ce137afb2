"""Run the demo: simulate a campus, start the services on a private loopback bus, replay a test
session through them, record everything, and report."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from common.recording import recording_summary
from services.demo.core import DemoConfig, plan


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

    def cmd(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "services.cli", *args]

    def env(self) -> dict[str, str]:
        import os
        e = dict(os.environ)
        e["HYLOC_CONNECT"] = f"tcp/127.0.0.1:{self.port}"
        e["PYTHONUNBUFFERED"] = "1"
        return e

    def start(self, name: str, *args: str, wait_for: str | None = None, timeout: float = 30.0) -> None:
        log = self.log_dir / f"{name}.log"
        f = open(log, "wb")  # noqa: SIM115 - owned by the child for its lifetime
        p = subprocess.Popen(self.cmd(*args), stdout=f, stderr=subprocess.STDOUT, env=self.env())
        self.procs.append((name, p, log))
        if wait_for:
            deadline = time.monotonic() + timeout
            while wait_for not in log.read_text(errors="replace"):
                if p.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"{name} did not start; see {log}:\n{log.read_text(errors='replace')[-2000:]}")
                time.sleep(0.1)
        print(f"  started {name:<9} -> {log}", flush=True)

    def run(self, name: str, *args: str, timeout: float = 3600.0) -> str:
        """Run a command to completion in the foreground (its output streams to the terminal)."""
        r = subprocess.run(self.cmd(*args), env=self.env(), timeout=timeout, stdout=subprocess.PIPE,
                           stderr=None, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"{name} failed with exit code {r.returncode}:\n{r.stdout[-2000:]}")
        return r.stdout

    def stop_all(self) -> None:
        for _name, p, log in reversed(self.procs):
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

    recording = out / "demo.mcap"
    print(f"[2] services on a private bus tcp/127.0.0.1:{svc.port} "
          f"(watch: hyloc status --connect tcp/127.0.0.1:{svc.port} --watch)", flush=True)
    try:
        svc.start("router", "router", "--listen", f"tcp/127.0.0.1:{svc.port}", wait_for="router: listening")
        svc.start("recorder", "record", "-o", str(recording), wait_for="recorder: recording")
        print(f"[3] replaying {cfg.duration_s:.0f} s of session {cfg.session} "
              f"at rate {cfg.rate or 'max'}", flush=True)
        rate = "max" if cfg.rate is None else str(cfg.rate)
        replay = subprocess.Popen(svc.cmd("replay", "nclt", "--data", str(data), "--session", cfg.session,
                                          "--end", str(cfg.duration_s), "--rate", rate), env=svc.env())
        time.sleep(2.0)
        print("[4] hyloc status while replaying:", flush=True)
        print(svc.run("status", "status", "--window", "1.5"), flush=True)
        replay.wait()
        time.sleep(0.5)
    finally:
        print("[5] stopping services", flush=True)
        svc.stop_all()
    s = recording_summary(recording)
    print(f"[6] recording {recording}: {s['message_count']} messages", flush=True)
    for k, n in sorted(s["per_topic"].items()):
        print(f"      {k}: {n}", flush=True)
    print(f"hyloc demo: done in {time.monotonic() - t0:.0f} s. Replay it with: "
          f"hyloc replay mcap {recording}", flush=True)
    return 0
