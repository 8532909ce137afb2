"""`hyloc replay nclt --kidnap` through real processes (issue 9, DESIGN §6): the recorded lidar, odom and
ground_truth keys show a jump ahead in the session with stamps strictly increasing, the scan period kept, odometry
continuous (re-based) and the true ground truth; the jump is announced only in replay/status."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest

from common.geometry import invert_transform
from common.messages import Odometry, PointCloud, PoseStamped, ReplayStatus, decode_message
from common.nclt import NcltSession
from common.recording import RecordedMessage, read_recording
from services.replayer.kidnap import kidnapped_sequence
from tests.support.handmade_nclt import write_session
from tests.support.procs import free_port, hyloc, router

pytestmark = pytest.mark.integration


def replay_and_record(root: Path, out: Path, *extra: str) -> tuple[list[RecordedMessage], str]:
    """Router, recorder and `hyloc replay nclt` as processes; the recording and the replayer's output."""
    port = free_port()
    r = router(port)
    rec = hyloc("record", "-o", str(out), port=port)
    try:
        rec.wait_for("recorder: recording")
        rep = hyloc("replay", "nclt", "--data", str(root), "--session", "2012-02-12", "--no-progress", *extra,
                    port=port)
        assert rep.wait(120) == 0, rep.output()
        time.sleep(0.5)
        assert rec.stop(signal.SIGINT) == 0
    finally:
        rec.kill()
        r.stop()
    return list(read_recording(out)), rep.output()


def rel(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    return invert_transform(T_a) @ T_b


def test_replay_with_a_kidnap_records_a_continuous_stream_and_the_event(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", n_scans=40)  # 5 Hz, 7.8 s
    s = NcltSession.open(root, "2012-02-12")
    msgs, output = replay_and_record(root, tmp_path / "k.mcap", "--rate", "max", "--kidnap", "2.1:5")
    assert "kidnaps 1" in output and "kidnapped 1 times, 26 scans played" in output, output
    decoded = [(m.key, decode_message(m.payload)) for m in msgs]
    scans = [d for _, d in decoded if isinstance(d, PointCloud)]
    gts = [d for _, d in decoded if isinstance(d, PoseStamped)]
    odoms = [d for _, d in decoded if isinstance(d, Odometry)]
    statuses = [d for _, d in decoded if isinstance(d, ReplayStatus)]
    played = [*range(0, 11), *range(25, 40)]  # scans at 2.2 .. 4.8 s are skipped
    assert len(scans) == len(gts) == len(played)
    # the scans are the session's, in play order; stamps strictly increasing with the normal period
    for sc, i in zip(scans, played, strict=True):
        np.testing.assert_array_equal(sc.points, s.scan(i).points_base)
    st = np.array([sc.stamp_ns for sc in scans])
    np.testing.assert_array_equal(np.diff(st), np.diff(s.stamps_ns)[np.array(played[:-1])])
    assert st[0] == s.stamps_ns[0]
    # the same on every key: odometry (100 Hz and at each scan) and ground truth strictly ordered in time
    o_st = np.array([o.stamp_ns for o in odoms])
    assert np.all(np.diff(o_st) >= 0) and np.diff(o_st).max() <= 20_000_000
    assert [g.stamp_ns for g in gts] == st.tolist()
    # ground truth: the true pose of each scan played (the 2.9 m jump is real in the map)
    for g, i in zip(gts, played, strict=True):
        np.testing.assert_allclose(g.T_map_base.matrix(), s.T_map_base[i], atol=1e-12)
    # odometry at the scans: the step across the jump is the normal step 10 -> 11; later, the source's motion
    at_scan = {o.stamp_ns: o.T_odom_base.matrix() for o in odoms if o.covariance is None}
    T = np.stack([at_scan[t] for t in st.tolist()])
    src = np.array(played)
    np.testing.assert_allclose(rel(T[10], T[11]), rel(s.T_odom_base[10], s.T_odom_base[11]), atol=1e-9)
    np.testing.assert_allclose(rel(T[11], T[-1]), rel(s.T_odom_base[25], s.T_odom_base[39]), atol=1e-9)
    np.testing.assert_allclose(rel(T[:-1], T[1:]), rel(s.T_odom_base[src[:-1]], s.T_odom_base[src[:-1] + 1]),
                               atol=1e-9)
    # the 100 Hz samples are what the in-process plan says (re-based, re-stamped), continuous at the jump
    p = kidnapped_sequence(s.stamps_ns, s.T_odom_base, s.T_map_base, at_to_s=[(2.1, 5.0)])
    _, want_st, want_T = p.odometry(s.odometry.stamps_ns, s.odometry.T)
    hz = [o for o in odoms if o.covariance is not None]
    np.testing.assert_array_equal([o.stamp_ns for o in hz], want_st)
    np.testing.assert_allclose(np.stack([o.T_odom_base.matrix() for o in hz]), want_T, atol=1e-9)
    before = [o for o in hz if o.stamp_ns < st[11]][-1]
    step = rel(before.T_odom_base.matrix(), T[11])
    assert np.linalg.norm(step[:3, 3]) < 0.05  # ~1 cm, not the 2.9 m the scans jumped
    # announced only in replay/status, with the first scan after the jump
    events = [e for e in statuses[-1].events if e.get("type") == "kidnap"]
    assert len(events) == 1 and statuses[-1].state == "finished"
    ev = events[0]
    assert ev["stamp_ns"] == st[11] and ev["to_stamp_ns"] == s.stamps_ns[25] and ev["from_stamp_ns"] == s.stamps_ns[10]
    assert ev["from_s"] == pytest.approx(2.0) and ev["to_s"] == pytest.approx(5.0)
    assert all(d.stamp_ns == sc.stamp_ns for d, sc in zip(gts, scans, strict=True))


def test_kidnap_beyond_the_session_is_a_one_line_error(tmp_path: Path) -> None:
    root = write_session(tmp_path / "nclt", n_scans=10)
    p = hyloc("replay", "nclt", "--data", str(root), "--session", "2012-02-12", "--kidnap", "1:30", port=free_port())
    assert p.wait(30) == 1
    out = p.output()
    assert "hyloc: error: --kidnap 1:30: the target is beyond the session" in out and "Traceback" not in out
