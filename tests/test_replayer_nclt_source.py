"""The NCLT replay source in-process: message order per scan, windowing, and looping with
monotonic stamps and continuous (re-based) odometry."""

from __future__ import annotations

from itertools import islice
from pathlib import Path

import numpy as np

from common.geometry import Pose
from common.messages import Odometry, PointCloud, PoseStamped
from common.nclt import NcltSession
from services.replayer.core import ReplayTimingConfig, Timeline
from services.replayer.nclt_source import NcltSource
from tests.support.handmade_nclt import write_session


def built(timeline: Timeline, n: int | None = None) -> list:
    return [(s, s.item.build(s.shift_ns, s.pass_index)) for s in islice(timeline, n)]


def test_every_scan_is_preceded_by_its_odometry_and_ground_truth(tmp_path: Path) -> None:
    session = NcltSession.open(write_session(tmp_path, n_scans=6), "2012-02-12")
    msgs = [m for _, m in built(Timeline(NcltSource(session), ReplayTimingConfig(rate=None)))]
    scans = [i for i, m in enumerate(msgs) if isinstance(m, PointCloud)]
    assert len(scans) == 6
    for k, i in enumerate(scans):
        t = int(session.stamps_ns[k])
        assert msgs[i].stamp_ns == t
        assert isinstance(msgs[i - 1], PoseStamped) and msgs[i - 1].stamp_ns == t
        assert isinstance(msgs[i - 2], Odometry) and msgs[i - 2].stamp_ns == t
        assert Pose.from_matrix(session.T_odom_base[k]).allclose(msgs[i - 2].T_odom_base, 1e-12)
    stamps = [m.stamp_ns for m in msgs]
    assert stamps == sorted(stamps) and stamps[0] == session.stamps_ns[0] and stamps[-1] == session.stamps_ns[-1]


def test_loop_keeps_stamps_monotonic_and_odometry_continuous(tmp_path: Path) -> None:
    session = NcltSession.open(write_session(tmp_path, n_scans=6), "2012-02-12")
    src = NcltSource(session)
    one_pass = len(src.stamps)
    out = built(Timeline(src, ReplayTimingConfig(rate=None, loop=True)), 2 * one_pass + 5)
    stamps = [m.stamp_ns for _, m in out]
    assert stamps == sorted(stamps)
    assert out[one_pass][0].pass_index == 1 and out[one_pass][0].shift_ns > 0
    # the scan odometry of pass 1's first scan continues from pass 0's last scan
    scan_odom = [(s.pass_index, m) for s, m in out if isinstance(m, Odometry) and m.covariance is None]
    pass0 = [m.T_odom_base.matrix() for p, m in scan_odom if p == 0]
    pass1 = [m.T_odom_base.matrix() for p, m in scan_odom if p == 1]
    np.testing.assert_allclose(pass1[0], pass0[-1], atol=1e-9)
    # within pass 1, odometry moves as in pass 0
    first0, second0, first1, second1 = pass0[0], pass0[1], pass1[0], pass1[1]
    np.testing.assert_allclose(np.linalg.inv(first1) @ second1, np.linalg.inv(first0) @ second0, atol=1e-9)


def test_window_counts_match_what_is_replayed(tmp_path: Path) -> None:
    session = NcltSession.open(write_session(tmp_path, n_scans=20), "2012-02-12")
    src = NcltSource(session)
    cfg = ReplayTimingConfig(rate=None, start_s=1.0, end_s=2.0, topics=["hyloc/*/lidar/points"])
    items = list(Timeline(src, cfg))
    assert len(items) == src.count_in_window(cfg) == 5
