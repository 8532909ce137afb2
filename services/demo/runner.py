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
from typing import Any

from common.errors import HylocError
from common.messages import PoseEstimate, PoseStamped
from common.recording import read_recording, recording_summary
from services.demo.core import (
    DemoConfig,
    DemoError,
    LocalisationReport,
    kidnap_outcomes,
    kidnap_plan,
    last_line,
    localisation_report,
    plan,
)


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


REPO = Path(__file__).resolve().parents[2]


def _model_meta(path: Path) -> dict[str, Any]:
    """A System 1 model's metadata (world_id, bev_config, ...), checksum verified (common.gp_checkpoint)."""
    from common.gp_checkpoint import load_checkpoint

    return load_checkpoint(path)[0]


def _world_of_model(path: Path) -> str | None:
    try:
        return str(_model_meta(path).get("world_id"))
    except HylocError:  # a corrupt or foreign file is simply not the model of this world
        return None


def find_model(cfg: DemoConfig, out: Path, world: str) -> Path | None:
    """The System 1 model of this world: the configured one, else OUT/<world folder>_gp.pt, else the one
    shipped in models/ (the command that made it is in models/README.md); None when none fits."""
    if cfg.model:
        return Path(cfg.model)
    name = world.split(":")[0]
    for p in (out / f"{name}_gp.pt", REPO / "models" / f"{name}_gp.pt"):
        if p.is_file() and _world_of_model(p) == world:
            return p
    return None


def kidnap_stamps(recording: Path) -> list[int]:
    """Output stamps of the first scan after each kidnap, from the last replay/status in the recording."""
    from common.messages import ReplayStatus

    last = None
    for m in read_recording(recording):
        if m.key.endswith("/replay/status"):
            last = ReplayStatus.decode(m.payload)
    return [int(e["stamp_ns"]) for e in (last.events if last else ()) if e.get("type") == "kidnap"]


def run_demo(cfg: DemoConfig, available: set[str]) -> int:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    (out / "effective_config.json").write_text(cfg.model_dump_json(indent=2))
    p = plan(available)
    if p.missing:
        raise DemoError("this installation lacks " + "; ".join(p.missing))
    print("hyloc demo: " + " -> ".join(p.steps), flush=True)

    # the folder's name is part of the world's identity (DESIGN §3 world_id): keep it per preset
    data = out / f"{cfg.preset}_world"
    svc = Services(_free_port(), out / "logs")
    t0 = time.monotonic()
    world_json = data / "sim_world.json"
    if world_json.is_file() and json.loads(world_json.read_text()).get("seed") == cfg.seed \
            and json.loads(world_json.read_text()).get("preset") == cfg.preset:
        print(f"[1] simulated world already in {data} (delete it to regenerate)", flush=True)
    else:
        print(f"[1] simulating the '{cfg.preset}' world (16 NCLT sessions) into {data}", flush=True)
        svc.run("sim", "sim", "--preset", cfg.preset, "--out", str(data), "--seed", str(cfg.seed),
                *(["--config", cfg.sim_config] if cfg.sim_config else []))
    print(f"    map of the world and routes: {data / 'sim_map.png'}", flush=True)

    map_path = out / "ndt_map.npz"
    if map_path.is_file() and map_path.stat().st_mtime > world_json.stat().st_mtime:
        print(f"[2] NDT map already in {map_path}", flush=True)
    else:
        print(f"[2] building the NDT map of the 8 training sessions -> {map_path}", flush=True)
        svc.run("map", "map", "build", "--data", str(data), "-o", str(map_path))
    print(f"    top view of the map: {map_path.with_suffix('.png')}", flush=True)
    from common.ndt_map import NdtMap

    world = NdtMap.load(map_path).world_id
    model = find_model(cfg, out, world) if cfg.system1 == "gp" else None
    if cfg.system1 == "ground_truth":
        print("[3] seeds: ground truth + 10 m noise (test tool, no System 1)", flush=True)
    elif model is None:
        model = out / f"{world.split(':')[0]}_gp.pt"
        print(f"[3] training System 1 for world {world} -> {model} (the longest step; later runs reuse it)",
              flush=True)
        train = ["gp", "train", "--data", str(data), "-o", str(model), "--preset", "small"]
        svc.run("gp train", *train, *(["--config", cfg.train_config] if cfg.train_config else []))
    else:
        print(f"[3] System 1 model {model} (world {world})", flush=True)
    meta = _model_meta(model) if model is not None else {}
    verified = bool((meta.get("place_bank") or {}).get("polar"))  # map places are matched as its descriptors are
    if model is not None and not cfg.model and verified and "map_places" not in meta:
        # the demo's own model (shipped or trained) gets the places of the map: streets no training drove
        target = out / f"{world.split(':')[0]}_gp.pt"
        print(f"    adding the map's places to it -> {target} (hyloc gp places; later runs reuse it)", flush=True)
        svc.run("gp places", "gp", "places", "--model", str(model), "--map", str(map_path),
                *([] if target == model else ["-o", str(target)]))
        model = target

    recording = out / "demo.mcap"
    print(f"[4] services on a private bus tcp/127.0.0.1:{svc.port} "
          f"(watch: hyloc status --connect tcp/127.0.0.1:{svc.port} --watch)", flush=True)
    try:
        svc.start("router", "router", "--listen", f"tcp/127.0.0.1:{svc.port}", wait_for="router: listening")
        svc.start("recorder", "record", "-o", str(recording), wait_for="recorder: recording")
        if model is not None:
            bev_json = out / "bev_config.json"  # the bev node renders what the model was trained on
            try:
                bev_json.write_text(json.dumps({"bev": _model_meta(model)["bev_config"]}, indent=2))
            except KeyError as e:
                raise DemoError(f"{model}: not a System 1 model of `hyloc gp train` (no bev_config)") from e
            svc.start("bev", "bev", "--config", str(bev_json), wait_for="bev: ", timeout=120)
            svc.start("gp", "gp", "serve", "--model", str(model), "--map", str(map_path),
                      wait_for="gp serve: model", timeout=120)
            svc.start("mcl", "mcl", "--map", str(map_path), "--init", "gp", wait_for="mcl: init", timeout=120)
        else:
            svc.start("mcl", "mcl", "--map", str(map_path), "--init", "fixed", wait_for="mcl: init", timeout=120)
            svc.start("gt_seeder", "--world-id", world, wait_for="gt_seeder:", module="services.demo.gt_seeder")
        replay_args = ["replay", "nclt", "--data", str(data), "--session", cfg.session, "--end", str(cfg.duration_s),
                       "--lockstep"]
        from common.nclt import NcltSession

        stamps = NcltSession.open(data, cfg.session).stamps_ns
        plan_at = cfg.kidnap_at or kidnap_plan(cfg.kidnaps, cfg.duration_s, (stamps[-1] - stamps[0]) / 1e9)
        if plan_at:
            replay_args += ["--kidnap", *plan_at]
        chain = "bev -> gp -> mcl" if model is not None else "gt_seeder -> mcl"
        print(f"[5] replaying {cfg.duration_s:.0f} s of test session {cfg.session} in lockstep with {chain}, "
              f"kidnaps {' '.join(plan_at) or 'none'} (AT:TO s; announced only in replay/status)", flush=True)
        replay_log = out / "logs" / "replayer.err.log"
        with open(replay_log, "wb") as err:  # the replayer's stdout (its summary) goes to the terminal
            replay = subprocess.Popen(svc.cmd(*replay_args), env=svc.env(), stderr=err)
            time.sleep(3.0)
            print("[6] hyloc status while replaying:", flush=True)
            print(svc.run("status", "status", "--window", "1.5"), flush=True)
            replay.wait()
        if replay.returncode != 0:
            raise DemoError(f"replayer failed with exit code {replay.returncode}: "
                            f"{last_line(replay_log.read_text(errors='replace'))} (log: {replay_log})")
        time.sleep(0.5)
    finally:
        print("[7] stopping services", flush=True)
        svc.stop_all()
    s = recording_summary(recording)
    print(f"[8] recording {recording}: {s['message_count']} messages", flush=True)
    for k, n in sorted(s["per_topic"].items()):
        print(f"      {k}: {n}", flush=True)
    report = report_localisation(recording, out / "localisation.png")
    kidnaps = kidnap_outcomes(report, kidnap_stamps(recording))
    figures = {**report.figures(), "kidnaps": [
        {"stamp_ns": k.stamp_ns, "updates_to_detect": k.updates_to_detect,
         "updates_to_relocalise": k.updates_to_relocalise} for k in kidnaps]}
    (out / "localisation.json").write_text(json.dumps(figures, indent=2) + "\n")
    what = "hybrid localisation (System 1 seeds, System 2)" if model is not None else "System 2 (ground-truth seeds)"
    print(f"[9] {what} against ground truth: {report.summary()}", flush=True)
    for n, k in enumerate(kidnaps, 1):
        det = f"detected after {k.updates_to_detect} updates" if k.detected else "NOT detected"
        back = f"re-localised after {k.updates_to_relocalise}" if k.recovered else "not re-localised"
        print(f"    kidnap {n}: {det}, {back}", flush=True)
    print(f"    plot: {out / 'localisation.png'}, figures: {out / 'localisation.json'}", flush=True)
    print(f"hyloc demo: done in {time.monotonic() - t0:.0f} s. Replay it with: "
          f"hyloc replay mcap {recording}", flush=True)
    return 0
