"""zenoh-cli with hyloc's decoder against real processes (issue 10): `zenoh subscribe -k 'hyloc/**' --decoder hyloc`
prints a replay's scans, odometry, ground truth, BEVs, seeds and poses summarised; garbage as one line;
`liveliness get` lists the services; `get` on `hyloc/@info/**` prints their self-descriptions decoded."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common import topics
from common.bus import Bus, BusConfig, wait_for_subscribers
from common.messages import PoseSeed
from common.nclt import NcltSession
from tests.support.handmade_nclt import write_session
from tests.support.procs import REPO, Proc, free_port, hyloc, router

pytestmark = pytest.mark.integration
ZENOH = str(Path(sys.executable).parent / "zenoh")  # the venv's console script of zenoh-cli
RECORDING = REPO / "recordings" / "regression" / "tiny_kidnap.mcap"  # has mcl/pose and gp/seed
N_SCANS = 6


def zenoh_args(port: int, *cmd: str) -> list[str]:
    # multicast scouting off: the test talks to its own router only, never to a neighbour's bus
    return [ZENOH, "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
            "--cfg", "scouting/multicast/enabled:false", *cmd]


def zenoh_once(port: int, *cmd: str) -> str:
    r = subprocess.run(zenoh_args(port, *cmd), capture_output=True, text=True, timeout=30, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    return r.stdout


def test_zenoh_cli_decodes_a_running_pipeline(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", n_scans=N_SCANS)
    stamps = NcltSession.open(root, "2012-02-12").stamps_ns.tolist()
    port = free_port()
    r = router(port)
    bev = sub = None
    try:
        bev = hyloc("bev", port=port)
        sub = Proc(zenoh_args(port, "subscribe", "-k", "hyloc/**", "--decoder", "hyloc"), name="zenoh subscribe")
        bev.wait_for("bev: ", timeout=60)
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        with Bus("tester", conn, token=False, handle_signals=False) as bus:
            # a key only the zenoh-cli subscriber matches: once matched, it is listening
            probe = bus.publisher(bus.key("zenoh_cli_probe"))
            assert wait_for_subscribers(bus, probe.key, 20), sub.output()
            bus.publisher(bus.key(topics.GP_SEED)).put_raw(b"\x93not a seed", "application/msgpack;PoseSeed/1")
            sub.wait_for("hyloc/robot0/gp/seed hyloc: cannot decode 11 bytes", timeout=20)

            rep = hyloc("replay", "nclt", "--data", str(root), "--session", "2012-02-12", "--rate", "max",
                        "--no-progress", port=port)
            assert rep.wait(60) == 0, rep.output()
            rep = hyloc("replay", "mcap", str(RECORDING), "--rate", "max", "--no-progress",
                        "--topics", "hyloc/*/mcl/pose", "hyloc/*/gp/seed", port=port)
            assert rep.wait(60) == 0, rep.output()
            sub.wait_for("PoseEstimate/1", timeout=20)
            bev_line = sub.wait_for(f"BevImage/1 #{N_SCANS - 1} ", timeout=20)
            # the replayer's and bev's samples come over different links in no set order, and the big clouds
            # take the subscriber longest to print: wait for the last of every key counted below (seq per key)
            for last in (f"hyloc/robot0/lidar/points PointCloud/1 #{N_SCANS - 1} ",
                         f"hyloc/robot0/ground_truth PoseStamped/1 #{N_SCANS - 1} ", "state finished"):
                sub.wait_for(last, timeout=20)

            alive = zenoh_once(port, "liveliness", "get", "-k", topics.ALIVE_ALL, "-t", "3")
            info = zenoh_once(port, "get", "-s", topics.INFO_ALL, "--decoder", "hyloc")
    finally:
        if sub is not None:
            sub.kill()  # zenoh-cli subscribes until interrupted; its output so far is what is checked
        if bev is not None:
            bev.stop(signal.SIGINT)
        r.stop()

    out = sub.output()
    assert "Traceback" not in out, out[-3000:]
    lines = out.splitlines()
    # every scan, with its exact stamp, shape and dtype: never the points themselves
    scans = [ln for ln in lines if ln.startswith("hyloc/robot0/lidar/points PointCloud/1 ")]
    assert len(scans) == N_SCANS, out[-3000:]
    for i, (ln, t) in enumerate(zip(scans, stamps, strict=True)):
        s, ns = divmod(t, 1_000_000_000)
        assert f"t={s}.{ns:09d} [base_link]" in ln
        assert re.search(rf"\| points \({2000 + i}, 3\) <f4 \[-?\d", ln), ln  # write_session: 2000 + i points
        assert len(ln) < 300
    gts = [ln for ln in lines if ln.startswith("hyloc/robot0/ground_truth PoseStamped/1 ")]
    assert len(gts) == N_SCANS and all(re.search(r"T_map_base xyz \(.+\) m yaw -?\d+\.\d\d°", g) for g in gts)
    assert any(ln.startswith("hyloc/robot0/odom Odometry/1 ") and "T_odom_base xyz" in ln for ln in lines)
    assert any("ReplayStatus/1" in ln and "state finished" in ln for ln in lines)
    assert re.search(r"\| image \(\d+, \d+\) \|u1 \[0, \d+\] \| resolution_m [\d.]+ .*\| n_scans \d+ ", bev_line), \
        bev_line
    poses = [ln for ln in lines if ln.startswith("hyloc/robot0/mcl/pose PoseEstimate/1 ")]
    assert poses and any("status localised" in p and "T_map_base xyz (" in p for p in poses), poses[:3]
    # the recording's seeds are of today's version (recordings/regression, tests.support.make_regression)
    assert any(ln.startswith(f"hyloc/robot0/gp/seed PoseSeed/{PoseSeed.VERSION} ") and "position_cov σ xyz" in ln
               for ln in lines)

    assert "hyloc/@alive/robot0/bev" in alive and "ALIVE" in alive, alive
    bev_info = [ln for ln in info.splitlines() if ln.startswith("hyloc/@info/robot0/bev info | service bev")]
    assert len(bev_info) == 1, info
    assert "publishes hyloc/robot0/bev" in bev_info[0] and "subscribes " in bev_info[0], bev_info
    assert re.search(r"counters in \d+, out [1-9]\d*, dropped 0, bad 0", bev_info[0]), bev_info
