"""All 24 start orders of router, bev, gp serve and mcl --init gp (issue 11; the test runs 3 of them).

For each permutation of the four, on a private loopback router port: start each process after the previous one's
ready line (the router's "router: listening", bev's "bev: ", gp's "gp serve: model", mcl's "mcl: init"), join the
bus as a tap and wait until all four liveliness tokens are seen (the discovery time, counted from the last ready
line), replay 30 scans (`--end 6`, 5 Hz) of the tiny world's session 2012-02-12 under `--lockstep` with
`seed_wait_s` = `odom_wait_s` = 5 (so seed/odometry pairing is exact), then SIGINT every process (the router last).
It is the procedure of tests/integration/test_faults.py::test_every_start_order_gives_the_same_poses, with that
test's tap, fixtures and committed artifacts (recordings/regression/tiny_gp.pt, tiny_map.npz); the tiny world is
made once by tests.mcl_fixtures.make_tiny_sim in --cache.

Per order: the poses received, their statuses (runs of equal statuses), the largest position and rotation
difference to the first order's pose of the same scan, whether the stamps and statuses equal the first order's,
lockstep timeouts, the exit codes, the discovery time and the order's wall time. A failing order (a timeout, a
missing pose, a bad exit) is recorded with its error and the rest go on.

No process outlives the script: each child is started under `setpriv --pdeathsig KILL` (the kernel kills it when
the script dies, even by SIGKILL), SIGTERM/SIGHUP end the script through the same clean-up as SIGINT, and every
order's processes are killed in a `finally`.

Usage: nice -n 5 .venv/bin/python bench/start_orders.py [--cache /tmp/hyloc_start_orders] [--limit N] [--json]
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import shutil
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.machine_info import machine  # noqa: E402
from common import topics  # noqa: E402
from common.messages import PoseEstimate  # noqa: E402
from tests.integration.test_faults import MAP, MODEL, READY, REGRESSION, SESSION, Tap, statuses  # noqa: E402
from tests.mcl_fixtures import make_tiny_sim  # noqa: E402
from tests.support.procs import Proc, free_port  # noqa: E402

SERVICES = ("router", "bev", "gp", "mcl")
END_S = 6  # --end 6 at 5 Hz: 30 scans (31 poses: the scan at 6.0 s is played too)
MIN_POSES = 30
READY_TIMEOUT_S = 120.0
DISCOVERY_TIMEOUT_S = 60.0
REPLAY_TIMEOUT_S = 180.0
#: the kernel SIGKILLs a child whose parent died (setpriv execs the command, so the pid is the service's)
DEATHSIG = ["setpriv", "--pdeathsig", "KILL"] if shutil.which("setpriv") else []

LIVE: list[Proc] = []  # every child started, for the clean-up


def spawn(args: Sequence[str], port: int, name: str, env: dict[str, str] | None = None) -> Proc:
    """`python -m services.cli ARGS` on the private port (tests.support.procs.hyloc, with the death signal)."""
    p = Proc([*DEATHSIG, sys.executable, "-m", "services.cli", *args],
             env={"HYLOC_CONNECT": f"tcp/127.0.0.1:{port}", **(env or {})}, name=name)
    LIVE.append(p)
    return p


def service_args(name: str, port: int, bev_config: Path, mcl_config: Path) -> list[str]:
    return {"router": ["router", "--listen", f"tcp/127.0.0.1:{port}"],
            "bev": ["bev", "--config", str(bev_config)],
            "gp": ["gp", "serve", "--model", str(MODEL), "--map", str(MAP)],
            "mcl": ["mcl", "--map", str(MAP), "--init", "gp", "--config", str(mcl_config)]}[name]


def kill_all() -> None:
    for p in LIVE:
        p.kill()
    LIVE.clear()


def rotation_deg(p: PoseEstimate, q: PoseEstimate) -> float:
    """Angle of the relative rotation between two poses' quaternions (degrees)."""
    assert p.T_map_base is not None and q.T_map_base is not None
    a, b = p.T_map_base.quaternion, q.T_map_base.quaternion
    b = b if float(np.dot(a, b)) >= 0.0 else -b  # q and -q are the same rotation
    # 4 atan2(|a - b|, |a + b|): exact near 0, where 2 acos(a.b) loses about 1e-6 degrees to rounding
    return float(np.degrees(4.0 * np.arctan2(np.linalg.norm(a - b), np.linalg.norm(a + b))))


def run_order(order: Sequence[str], tiny_root: Path, bev_config: Path, mcl_config: Path) -> dict[str, Any]:
    """One start order; the poses (under "_poses", not in the JSON) and its figures, or its error."""
    port = free_port()
    procs: dict[str, Proc] = {}
    tap: Tap | None = None
    res: dict[str, Any] = {"order": "->".join(order), "ok": False, "error": None}
    t0 = time.monotonic()
    step = "start"
    try:
        t_ready = t0
        for name in order:
            step = f"start {name}"
            procs[name] = spawn(service_args(name, port, bev_config, mcl_config), port, name,
                                env={"HYLOC_CONNECT": ""} if name == "router" else None)
            procs[name].wait_for("router: listening" if name == "router" else READY[name], timeout=READY_TIMEOUT_S)
            t_ready = time.monotonic()
        step = "discovery"
        tap = Tap(port)
        seen: set[str] = set()
        while not set(SERVICES) <= seen:
            seen = {s for _, s in tap.bus.alive_services(timeout=0.5)}
            if time.monotonic() - t_ready > DISCOVERY_TIMEOUT_S:
                raise AssertionError(f"liveliness seen after {DISCOVERY_TIMEOUT_S} s: {sorted(seen)}")
        res["discovery_s"] = round(time.monotonic() - t_ready, 2)
        step = "replay"
        rep = procs["replay"] = spawn(["replay", "nclt", "--data", str(tiny_root), "--session", SESSION,
                                       "--no-progress", "--end", str(END_S), "--lockstep", "--lockstep-timeout", "30"],
                                      port, "replay")
        rc = rep.wait(REPLAY_TIMEOUT_S)
        if rc != 0:
            raise AssertionError(f"replay exit code {rc}: {rep.output()[-1500:]}")
        step = "poses"
        tap.wait("every scan's pose", lambda: len(tap.got[topics.MCL_POSE]) >= MIN_POSES, 30,
                 *procs.values())
        tap.poll()
        timeouts = [ln for ln in rep.output().splitlines() if "lockstep timeouts" in ln]
        res["lockstep_timeouts"] = (int(timeouts[-1].split("lockstep timeouts")[1].split(",")[0])
                                    if timeouts else None)
        step = "stop"
        exits: dict[str, int] = {}
        for name in [n for n in procs if n != "router"] + ["router"]:
            exits[name] = procs[name].stop(signal.SIGINT, timeout=15)
        res["exit_codes"] = exits
        poses = [m for _, m in tap.got[topics.MCL_POSE]]
        res.update(poses=len(poses), statuses=statuses(poses), _poses=poses)
        res["ok"] = all(c == 0 for c in exits.values()) and res["lockstep_timeouts"] == 0
        if not res["ok"]:
            res["error"] = f"exit codes {exits}, lockstep timeouts {res['lockstep_timeouts']}"
    except AssertionError as e:
        res["error"] = f"{step}: {str(e)[:2000]}"
    finally:
        if tap is not None:
            tap.close()
        for p in procs.values():
            p.kill()
        res["wall_s"] = round(time.monotonic() - t0, 1)
    return res


def compare(res: dict[str, Any], ref: list[PoseEstimate]) -> None:
    """Adds same_stamps, same_statuses, max_position_diff_m and max_rotation_diff_deg against `ref`."""
    poses: list[PoseEstimate] = res["_poses"]
    res["same_stamps"] = [p.source_stamp_ns for p in poses] == [p.source_stamp_ns for p in ref]
    res["same_statuses"] = [p.status for p in poses] == [p.status for p in ref]
    by_stamp = {p.source_stamp_ns: p for p in ref}
    dpos, drot = [], []
    for p in poses:
        q = by_stamp.get(p.source_stamp_ns)
        if q is None or (p.T_map_base is None) != (q.T_map_base is None):
            dpos.append(float("inf"))  # a scan the reference has no pose for, or a pose where it has none
            continue
        if p.T_map_base is None or q.T_map_base is None:
            continue
        dpos.append(float(np.linalg.norm(p.T_map_base.position - q.T_map_base.position)))
        drot.append(rotation_deg(p, q))
    res["max_position_diff_m"] = max(dpos, default=0.0)
    res["max_rotation_diff_deg"] = max(drot, default=0.0)
    res["same_poses"] = res["same_stamps"] and res["same_statuses"] and res["max_position_diff_m"] < 1e-3


def line(res: dict[str, Any]) -> str:
    if res.get("_poses") is None:
        return f"{res['order']:<24} FAILED after {res['wall_s']} s: {res['error'].splitlines()[0]}"
    return (f"{res['order']:<24} {'ok' if res['ok'] and res.get('same_poses') else 'DIFFERENT'} "
            f"poses {res['poses']} statuses {'>'.join(res['statuses'])} "
            f"max diff {res['max_position_diff_m']:.2e} m {res['max_rotation_diff_deg']:.2e} deg "
            f"discovery {res['discovery_s']} s wall {res['wall_s']} s")


def on_signal(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)  # through the same finally as Ctrl-C


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/hyloc_start_orders"),
                    help="where the tiny world is made once (make_tiny_sim)")
    ap.add_argument("--limit", type=int, default=24, help="run only the first N orders (a quick check)")
    ap.add_argument("--json", action="store_true", help="print only the JSON object")
    args = ap.parse_args(argv)
    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, on_signal)
    info = machine("eclipse-zenoh")
    started = datetime.datetime.now(datetime.UTC)
    t0 = time.monotonic()
    tiny = make_tiny_sim(args.cache)
    sim_s = time.monotonic() - t0
    orders = list(itertools.permutations(SERVICES))[:args.limit]
    results: list[dict[str, Any]] = []
    ref: list[PoseEstimate] | None = None
    ref_order = None
    try:
        with tempfile.TemporaryDirectory(prefix="hyloc_start_orders_") as tmp:
            bev_config, mcl_config = Path(tmp) / "bev.json", Path(tmp) / "mcl.json"
            geometry = json.loads((REGRESSION / "tiny_gp_kidnap.json").read_text())["model"]["bev_config"]
            bev_config.write_text(json.dumps({"bev": geometry}))
            mcl_config.write_text(json.dumps({"seed_wait_s": 5.0, "odom_wait_s": 5.0}))
            for order in orders:
                res = run_order(order, tiny.root, bev_config, mcl_config)
                if res.get("_poses") is not None:
                    if ref is None:  # the first order that gave poses is the reference
                        ref, ref_order = res["_poses"], res["order"]
                    compare(res, ref)
                results.append(res)
                if not args.json:
                    print(line(res), flush=True)
    finally:
        kill_all()
    done = [r for r in results if r.get("_poses") is not None]
    same = [r for r in done if r["ok"] and r["same_poses"]]
    disc = [r["discovery_s"] for r in done]
    worst = max(done, key=lambda r: r["max_position_diff_m"], default=None)
    slowest = max(done, key=lambda r: r["discovery_s"], default=None)
    for r in results:
        r.pop("_poses", None)
    out = {"bench": "start_orders", "date": started.isoformat(timespec="seconds"), "machine": info,
           "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
           "session": SESSION, "end_s": END_S, "reference_order": ref_order, "orders_run": len(results),
           "orders_with_poses": len(done), "orders_same_as_reference": len(same),
           "failed": [r["order"] for r in results if r not in same],
           "worst_position_diff": worst and {"order": worst["order"], "m": worst["max_position_diff_m"],
                                             "deg": worst["max_rotation_diff_deg"]},
           "discovery_s": disc and {"min": min(disc), "median": statistics.median(disc), "max": max(disc),
                                    "max_order": slowest and slowest["order"]},
           "order_wall_s": {"min": min(r["wall_s"] for r in results), "median": statistics.median(
               r["wall_s"] for r in results), "max": max(r["wall_s"] for r in results)} if results else None,
           "sim_s": round(sim_s, 1), "wall_s": round(time.monotonic() - t0, 1), "orders": results}
    print(json.dumps(out))
    return 0 if len(same) == len(results) else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt as e:  # Ctrl-C, SIGTERM, SIGHUP: the children are already gone (finally blocks)
        print(f"start_orders: interrupted ({e or 'SIGINT'}), every process stopped", file=sys.stderr)
        sys.exit(130)
