"""`hyloc replay nclt` through real processes: every scan recorded, ground truth matching (issue 3)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest

from common.messages import Odometry, PointCloud, PoseStamped, ReplayStatus, decode_message
from common.nclt import NcltSession
from common.recording import read_recording
from tests.support.handmade_nclt import write_session
from tests.support.procs import free_port, hyloc, router

pytestmark = pytest.mark.integration


def replay_and_record(root: Path, date: str, out: Path, *extra: str) -> list:
    port = free_port()
    r = router(port)
    rec = hyloc("record", "-o", str(out), port=port)
    try:
        rec.wait_for("recorder: recording")
        rep = hyloc("replay", "nclt", "--data", str(root), "--session", date, "--no-progress", *extra, port=port)
        assert rep.wait(120) == 0, rep.output()
        time.sleep(0.5)
        assert rec.stop(signal.SIGINT) == 0
    finally:
        rec.kill()
        r.stop()
    return list(read_recording(out))


def test_replay_records_every_scan_with_matching_ground_truth(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", n_scans=20)
    session = NcltSession.open(root, "2012-02-12")
    n_bin = len(list((root / "2012-02-12" / "velodyne_sync").glob("*.bin")))
    msgs = replay_and_record(root, "2012-02-12", tmp_path / "r.mcap", "--rate", "max")
    decoded = [(m.key, decode_message(m.payload)) for m in msgs]
    scans = [d for k, d in decoded if isinstance(d, PointCloud)]
    gts = [d for k, d in decoded if isinstance(d, PoseStamped)]
    odoms = [d for k, d in decoded if isinstance(d, Odometry)]
    assert len(scans) == n_bin == 20
    assert [s.stamp_ns for s in scans] == session.stamps_ns.tolist()
    for i, s in enumerate(scans):
        ref = session.scan(i)
        np.testing.assert_array_equal(s.points, ref.points_base)
        np.testing.assert_array_equal(s.ring, ref.laser_id)
    assert [g.stamp_ns for g in gts] == session.stamps_ns.tolist()
    for g, T in zip(gts, session.T_map_base, strict=True):
        np.testing.assert_allclose(g.T_map_base.matrix(), T, atol=1e-12)
    # order per scan: odometry at the scan's stamp, then ground truth, then the scan
    order = [(type(d).__name__, d.stamp_ns) for _, d in decoded if not isinstance(d, ReplayStatus)]
    for s in scans:
        i = order.index(("PointCloud", s.stamp_ns))
        assert order[i - 1] == ("PoseStamped", s.stamp_ns) and order[i - 2] == ("Odometry", s.stamp_ns)
    # 100 Hz odometry between the scans: ~ 20 samples per 0.2 s scan interval
    span_s = (scans[-1].stamp_ns - scans[0].stamp_ns) / 1e9
    assert len(odoms) == pytest.approx(100 * span_s + len(scans), abs=3)
    statuses = [d for _, d in decoded if isinstance(d, ReplayStatus)]
    assert statuses and statuses[-1].state == "finished" and statuses[-1].progress == 1.0


def test_replay_window_and_real_time_rate(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", n_scans=20)
    t0 = time.monotonic()
    msgs = replay_and_record(root, "2012-02-12", tmp_path / "r.mcap", "--start", "1.0", "--end", "2.0",
                             "--rate", "2", "--topics", "hyloc/*/lidar/points")
    scans = [decode_message(m.payload) for m in msgs if m.key.endswith("lidar/points")]
    assert {m.key for m in msgs} <= {"hyloc/robot0/lidar/points", "hyloc/robot0/replay/status"}
    # scans are 0.2 s apart: [1.0, 2.0) s after the first holds 5 of them
    assert len(scans) == 5
    first = NcltSession.open(root, "2012-02-12").stamps_ns[0]
    rel = [(s.stamp_ns - first) / 1e9 for s in scans]
    assert min(rel) >= 1.0 and max(rel) < 2.0
    # at rate 2 the 0.8 s of sensor time between the first and last scan take >= 0.4 s of wall time
    walls = [m.log_time_ns for m in msgs if m.key.endswith("lidar/points")]
    assert (walls[-1] - walls[0]) / 1e9 >= 0.35
    assert time.monotonic() - t0 < 60


def test_missing_session_is_a_one_line_error(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", n_scans=3)
    p = hyloc("replay", "nclt", "--data", str(root), "--session", "2012-05-11", port=free_port())
    assert p.wait(30) == 1
    assert "hyloc: error:" in p.output() and "2012-05-11" in p.output()
    assert "Traceback" not in p.output()


def test_replay_of_a_simulated_tiny_session_records_every_scan(tmp_path_factory: pytest.TempPathFactory,
                                                               tmp_path: Path) -> None:
    from tests.mcl_fixtures import SIM_TEST, make_tiny_sim

    tiny = make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")
    date = SIM_TEST[0]
    n_bin = len(list((tiny.root / date / "velodyne_sync").glob("*.bin")))
    session = NcltSession.open(tiny.root, date)
    assert len(session) == n_bin  # the simulator writes scans inside the ground-truth span only
    msgs = replay_and_record(tiny.root, date, tmp_path / "tiny.mcap", "--rate", "max")
    scans = [decode_message(m.payload) for m in msgs if m.key.endswith("/lidar/points")]
    gts = [decode_message(m.payload) for m in msgs if m.key.endswith("/ground_truth")]
    assert len(scans) == n_bin and len(gts) == n_bin
    assert all(isinstance(g, PoseStamped) for g in gts)
    for g, T, s in zip(gts, session.T_map_base, scans, strict=True):
        assert isinstance(g, PoseStamped) and isinstance(s, PointCloud)
        assert g.stamp_ns == s.stamp_ns
        np.testing.assert_allclose(g.T_map_base.matrix(), T, atol=1e-12)
    # far returns (beyond the int16 wrap at 63.8 m) survive the whole path
    assert max(float(np.abs(s.points).max()) for s in scans if isinstance(s, PointCloud)) > 63.8


def test_a_corrupt_scan_is_skipped_counted_and_named(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", n_scans=8)
    bad = sorted((root / "2012-02-12" / "velodyne_sync").glob("*.bin"))[3]
    bad.write_bytes(bad.read_bytes() + b"\x00\x01\x02")  # size no longer a multiple of 8
    port = free_port()
    r = router(port)
    rec = hyloc("record", "-o", str(tmp_path / "r.mcap"), port=port)
    try:
        rec.wait_for("recorder: recording")
        rep = hyloc("replay", "nclt", "--data", str(root), "--session", "2012-02-12", "--rate", "max",
                    "--no-progress", port=port)
        assert rep.wait(120) == 0, rep.output()
        time.sleep(0.5)
        assert rec.stop(signal.SIGINT) == 0
    finally:
        rec.kill()
        r.stop()
    assert bad.name in rep.output() and "bad 1" in rep.output(), rep.output()
    scans = [m for m in read_recording(tmp_path / "r.mcap") if m.key.endswith("/lidar/points")]
    assert len(scans) == 7
