"""Bad input on the bus through running services (issue 11): `hyloc bev`, `hyloc gp serve` (the committed tiny
System 1 model) and `hyloc mcl --init gp` (the committed tiny map) on a private loopback bus. On every input key
the test publishes garbage bytes, a truncated real message, a message of the wrong schema, an oversize one (over
the default bus max_message_bytes), NaN in a pose, a covariance or a geometry field; then the first scans of the
committed tiny_gp_kidnap recording (odometry and scans, in its order), one of them again (a duplicate) and one with
NaN points mixed in. Each service counts exactly its bad messages in its `hyloc/@info` counters (what `hyloc
status` shows) and keeps serving: one BEV, one seed and one pose per good scan, none for the duplicate."""

from __future__ import annotations

import contextlib
import json
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import msgpack
import numpy as np
import pytest

from common import topics
from common.bus import DEFAULT_MAX_MESSAGE_BYTES, Bus, BusConfig, Subscription, wait_for_subscribers
from common.errors import DecodeError
from common.geometry import Pose
from common.gp_checkpoint import load_checkpoint
from common.messages import BevImage, Odometry, PointCloud, PoseEstimate, PoseSeed
from common.recording import read_recording
from tests.support.procs import Proc, free_port, hyloc, router, wait_until

pytestmark = pytest.mark.integration
REG = Path(__file__).resolve().parents[2] / "recordings" / "regression"
MODEL, MAP, INPUT = REG / "tiny_gp.pt", REG / "tiny_map.npz", REG / "tiny_gp_kidnap.mcap"
N_SCANS = 6
M = TypeVar("M")
DUPLICATE = 2  # scan index published twice
NAN_SCAN = 4  # scan index published with NaN rows mixed in


def at_least(sub: Subscription, n: int) -> Callable[[], bool]:
    return lambda: len(sub) >= n


def decodable(decode: Callable[[bytes], M], payloads: list[bytes]) -> list[M]:
    out = []
    for p in payloads:
        with contextlib.suppress(DecodeError):
            out.append(decode(p))
    return out


def nan_wire(msg: BevImage | Odometry | PoseSeed, path: tuple[str, ...]) -> bytes:
    """`msg` on the wire with NaN at `path` (a scalar, a pose element, or every element of an array)."""
    w = msg.to_wire()
    if path[-1] == "data":
        a = np.frombuffer(w[path[0]]["data"], dtype=w[path[0]]["dtype"]).copy()
        a[0] = np.nan
        w[path[0]]["data"] = a.tobytes()
    else:
        target: Any = w
        for p in path[:-1]:
            target = target[p]
        last = path[-1]
        if last.isdigit():
            target[int(last)] = float("nan")
        else:
            target[last] = float("nan")
    return msgpack.packb(w, use_bin_type=True)


def test_every_service_counts_bad_input_on_every_key_and_keeps_serving(tmp_path: Path) -> None:
    meta, _ = load_checkpoint(MODEL)
    bev_cfg = tmp_path / "bev.json"
    bev_cfg.write_text(json.dumps({"bev": meta["bev_config"]}))
    inputs = [(m.key, m.payload, m.encoding) for m in read_recording(INPUT)
              if m.key.endswith(("/lidar/points", "/odom"))]
    scan_at = [i for i, (k, _, _) in enumerate(inputs) if k.endswith("/lidar/points")][:N_SCANS]
    scans = [PointCloud.decode(inputs[i][1]) for i in scan_at]
    stamps = [s.stamp_ns for s in scans]

    port = free_port()
    r = router(port)
    procs: list[Proc] = []
    try:
        bev = hyloc("bev", "--config", str(bev_cfg), port=port)
        gp = hyloc("gp", "serve", "--model", str(MODEL), "--map", str(MAP), port=port, name="gp serve")
        mcl = hyloc("mcl", "--map", str(MAP), "--init", "gp", port=port)
        procs += [bev, gp, mcl]
        bev.wait_for("bev: ", timeout=120)
        gp.wait_for("gp serve: model", timeout=180)
        mcl.wait_for("mcl: init", timeout=180)
        conn = BusConfig.model_validate({"connect": [f"tcp/127.0.0.1:{port}"]})
        with Bus("tester", conn, token=False, handle_signals=False) as bus:
            got = {k: bus.subscribe(bus.key(k), capacity=4096) for k in (topics.BEV, topics.GP_SEED, topics.MCL_POSE)}
            pubs = {k: bus.publisher(bus.key(k), block=True) for k in (topics.LIDAR_POINTS, topics.ODOM, topics.BEV,
                                                                       topics.GP_SEED)}
            for pub in pubs.values():
                assert wait_for_subscribers(bus, pub.key, 30), pub.key
            time.sleep(1.0)  # every subscriber of the three services reached the router, not just the first

            # ---- bad input, on every key a service subscribes to
            scan0 = inputs[scan_at[0]][1]
            odom0 = Odometry.decode(next(p for k, p, _ in inputs if k.endswith("/odom")))
            oversize = PointCloud(stamp_ns=stamps[0], points=np.zeros((600_000, 3), np.float32),
                                  intensity=np.zeros(600_000, np.uint8), ring=np.zeros(600_000, np.uint8)).encode()
            assert len(oversize) > DEFAULT_MAX_MESSAGE_BYTES
            g = meta["bev_config"]
            px = round(g["size_m"] / g["resolution_m"])
            good_bev = BevImage(stamp_ns=1, image=np.zeros((px, px), np.uint8), resolution_m=g["resolution_m"],
                                size_m=g["size_m"], z_min_m=g["z_min_m"], z_max_m=g["z_max_m"], n_scans=1,
                                source_stamp_ns=1)
            seed = PoseSeed(stamp_ns=1, source_stamp_ns=1, position=np.zeros(3), position_cov=np.eye(3),
                            quaternion=np.array([0.0, 0.0, 0.0, 1.0]), orientation_cov=np.eye(3),
                            world_id=meta["world_id"])
            bad = {
                topics.LIDAR_POINTS: [b"\x93garbage", scan0[: len(scan0) // 2], odom0.encode(), oversize],
                topics.ODOM: [b"\xc1\xc1", odom0.encode()[:30],
                              nan_wire(Odometry(stamp_ns=1, T_odom_base=Pose.identity(), covariance=None),
                                       ("T_odom_base", "position", "0"))],
                topics.BEV: [b"", good_bev.encode()[:-5], nan_wire(good_bev, ("resolution_m",))],
                topics.GP_SEED: [b"\xff" * 64, nan_wire(seed, ("position_cov", "data"))],
            }
            for key, payloads in bad.items():
                for payload in payloads:
                    pubs[key].put_raw(payload)

            # ---- then good input: the recording's odometry and scans, one scan at a time (lockstep by hand)
            start = 0
            for n, i in enumerate(scan_at):
                for _key, payload, enc in inputs[start:i]:
                    pubs[topics.ODOM].put_raw(payload, enc)
                start = i + 1
                if n == NAN_SCAN:
                    s = scans[n]
                    rows = np.insert(s.points, [0, len(s.points) // 2, len(s.points)], np.nan, axis=0)
                    pubs[topics.LIDAR_POINTS].publish(PointCloud(
                        stamp_ns=s.stamp_ns, points=rows, intensity=np.insert(s.intensity, [0, 0, 0], 0),
                        ring=np.insert(s.ring, [0, 0, 0], 0)))
                else:
                    pubs[topics.LIDAR_POINTS].put_raw(inputs[i][1], inputs[i][2])
                assert wait_until(at_least(got[topics.MCL_POSE], n + 1), 120), \
                    (mcl.output()[-3000:], gp.output()[-2000:])
                if n == DUPLICATE:  # the same scan again: refused by bev and mcl, no BEV, no pose
                    pubs[topics.LIDAR_POINTS].put_raw(inputs[i][1], inputs[i][2])
            want_bad = {"bev": 4 + 3 + 1, "gp": 3, "mcl": 4 + 3 + 2 + 1}

            def infos() -> dict[str, dict]:
                return {str(x["service"]): x for x in bus.service_infos(timeout=2.0)}

            assert wait_until(lambda: {s: infos().get(s, {}).get("counters", {}).get("bad") for s in want_bad}
                              == want_bad, 30), infos()
            time.sleep(1.0)  # nothing more comes (a duplicate pose would arrive by now)
            counters = {s: infos()[s]["counters"] for s in want_bad}
            out = {k: [x.payload for x in sub.drain()] for k, sub in got.items()}
        for p in procs:
            assert p.stop(signal.SIGINT) == 0, p.output()[-3000:]
    finally:
        for p in procs:
            p.kill()
        r.stop()

    # each service counted exactly its bad messages (and dropped none) ...
    assert {s: (c["bad"], c["dropped"]) for s, c in counters.items()} == {s: (n, 0) for s, n in want_bad.items()}
    # ... and served every good scan once: one BEV, one seed, one pose per scan stamp
    # (the test's own bad BEVs and seeds are on those keys too: they do not decode)
    bevs = decodable(BevImage.decode, out[topics.BEV])
    seeds = decodable(PoseSeed.decode, out[topics.GP_SEED])
    poses = decodable(PoseEstimate.decode, out[topics.MCL_POSE])
    assert [b.source_stamp_ns for b in bevs] == stamps, bev.output()[-3000:]
    assert [s.source_stamp_ns for s in seeds] == stamps, gp.output()[-3000:]
    assert [p.source_stamp_ns for p in poses] == stamps, mcl.output()[-3000:]
    assert "1 stale scans" in bev.output() and "3 non-finite points" in bev.output(), bev.output()[-2000:]
    assert "1 stale scans" in mcl.output() and "3 non-finite points" in mcl.output(), mcl.output()[-2000:]
    # the oversize scan was a valid message: only the size limit made it bad (decoded, it would be a scan without
    # odometry, not a bad message)
    assert "0 BEVs refused" in gp.output(), gp.output()[-2000:]  # a NaN geometry never reached the model
