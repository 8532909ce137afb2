"""NCLT source of the replayer: a session's scans, odometry and ground truth as bus messages.

Order (DESIGN §4): odometry at 100 Hz from odometry_mu_100hz; for every scan, first an odometry
sample at the scan's exact stamp, then ground truth at that stamp, then the scan. The stream starts
at the first kept scan and ends with the last one, so --start/--end count from the first scan.

With a kidnap plan (services/replayer/kidnap.py: --kidnap, --kidnap-every) the source plays the
plan's PlayedSequence: the scans after each jump, their odometry (at the scan and at 100 Hz) re-based
and re-stamped, their true ground truth; the first scan after a jump carries the jump's replay/status
event (`ReplayItem.event`; so do its odometry and ground truth, in case --topics filters the scan out).

On --loop, every pass shifts stamps by the played span (monotonic) and re-bases odometry so it
stays continuous; ground truth jumps back to the start, which `replay/status` announces as an event
(the robot was "kidnapped" to the session start).
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial

import numpy as np

from common import topics
from common.geometry import Pose, invert_transform, matrix_to_quat
from common.messages import Message, Odometry, PointCloud, PoseStamped
from common.nclt import NcltSession
from services.replayer.core import ReplayItem, ReplayTimingConfig
from services.replayer.kidnap import PlayedSequence, play_sequence

ODOM, SCAN_ODOM, GT, SCAN = 0, 1, 2, 3


class NcltSource:
    """Builds ReplayItems for one session lazily (a scan is decoded only when it is published)."""

    def __init__(self, session: NcltSession, robot: str = topics.DEFAULT_ROBOT,
                 plan: PlayedSequence | None = None) -> None:
        self.session = session
        self.keys = {k: topics.key(s, robot) for k, s in (
            (ODOM, topics.ODOM), (SCAN_ODOM, topics.ODOM), (GT, topics.GROUND_TRUTH), (SCAN, topics.LIDAR_POINTS))}
        s = session
        # no plan: the session as it is (one segment, nothing shifted or re-based)
        self.plan = plan if plan is not None else play_sequence(s.stamps_ns, s.T_odom_base, s.T_map_base)
        p = self.plan
        odom_idx, odom_stamps, self._T_odom = p.odometry(s.odometry.stamps_ns, s.odometry.T)
        self._odom_src = odom_idx  # index into the 100 Hz track (for its covariance)
        n = len(p.stamp_ns)
        # merged schedule: (stamp, order-within-stamp, kind, index); at equal stamps the 100 Hz sample
        # comes first, then the scan's odometry, ground truth and the scan itself
        stamps = np.concatenate([odom_stamps, np.repeat(p.stamp_ns, 3)])
        kinds = np.concatenate([np.full(len(odom_idx), ODOM), np.tile([SCAN_ODOM, GT, SCAN], n)])
        index = np.concatenate([np.arange(len(odom_idx)), np.repeat(np.arange(n), 3)])
        order = np.lexsort((kinds, stamps))
        self.stamps, self.kinds, self.index = stamps[order], kinds[order], index[order]
        self._odom_stamps = odom_stamps
        self.span_T_odom = p.T_odom_base[-1] @ invert_transform(p.T_odom_base[0])  # odometry over one pass
        self._odom_cov = s.odometry.cov
        # quaternions of every pose once, as batches: per message they would dominate the replay cost
        self._q_odom = matrix_to_quat(self._T_odom[:, :3, :3])
        self._q_scan_odom = matrix_to_quat(p.T_odom_base[:, :3, :3])
        self._q_gt = matrix_to_quat(p.T_map_base[:, :3, :3])
        # the jump's event rides on the target scan's items (played position -> event)
        first_after = np.flatnonzero(np.diff(p.segment) > 0) + 1
        self._events = dict(zip(first_after.tolist(), p.events(), strict=True))
        self.kind = "nclt"
        self.label = session.date
        self.publishes_status = True

    def wait_key(self, cfg: ReplayTimingConfig) -> str | None:
        return self.keys[SCAN]

    def describe(self) -> str:
        s = self.session
        skipped = {k: v for k, v in s.skipped.items() if v}
        jumps = len(self.plan.jumps)
        return (f"NCLT {s.paths.root} session {s.date}: {len(s)} scans ({s.duration_s:.0f} s)"
                f"{f', skipped {skipped}' if skipped else ''}"
                f"{f'; kidnapped {jumps} times, {len(self.plan.scan_index)} scans played' if jumps else ''}")

    def count_in_window(self, cfg: ReplayTimingConfig) -> int:
        rel = self.stamps - self.stamps[0]
        keep = rel >= int(cfg.start_s * 1e9)
        if cfg.end_s is not None:
            keep &= rel < int(cfg.end_s * 1e9)
        if cfg.topics is not None:
            from common.topics import key_matches
            ok = {k: any(key_matches(e, key) for e in cfg.topics) for k, key in self.keys.items()}
            keep &= np.array([ok[int(k)] for k in self.kinds]) if len(self.kinds) else keep
        return int(np.count_nonzero(keep))

    def _odom_pose(self, T: np.ndarray, q: np.ndarray, pass_index: int) -> Pose:
        """T_odom_base on pass `pass_index`: re-based by the odometry of the passes before it."""
        if pass_index == 0:
            return Pose(T[:3, 3], q)
        return Pose.from_matrix(np.linalg.matrix_power(self.span_T_odom, pass_index) @ T)

    def _odom(self, j: int, shift_ns: int, pass_index: int) -> Message:
        i = int(self._odom_src[j])
        cov = None if self._odom_cov is None else self._odom_cov[i]
        return Odometry(stamp_ns=int(self._odom_stamps[j]) + shift_ns,
                        T_odom_base=self._odom_pose(self._T_odom[j], self._q_odom[j], pass_index), covariance=cov)

    def _scan_odom(self, m: int, shift_ns: int, pass_index: int) -> Message:
        p = self.plan
        return Odometry(stamp_ns=int(p.stamp_ns[m]) + shift_ns,
                        T_odom_base=self._odom_pose(p.T_odom_base[m], self._q_scan_odom[m], pass_index),
                        covariance=None)

    def _gt(self, m: int, shift_ns: int, pass_index: int) -> Message:
        p = self.plan
        return PoseStamped(stamp_ns=int(p.stamp_ns[m]) + shift_ns,
                           T_map_base=Pose(p.T_map_base[m, :3, 3], self._q_gt[m]))

    def _scan(self, m: int, shift_ns: int, pass_index: int) -> Message:
        sc = self.session.scan(int(self.plan.scan_index[m]))
        return PointCloud(stamp_ns=int(self.plan.stamp_ns[m]) + shift_ns, points=sc.points_base,
                          intensity=sc.intensity, ring=sc.laser_id)

    def __call__(self) -> Iterator[ReplayItem]:
        makers = {ODOM: self._odom, SCAN_ODOM: self._scan_odom, GT: self._gt, SCAN: self._scan}
        events = self._events
        for t, k, i in zip(self.stamps.tolist(), self.kinds.tolist(), self.index.tolist(), strict=True):
            ev = events.get(i) if k != ODOM else None
            yield ReplayItem(t_ns=t, key=self.keys[k], build=partial(makers[k], i), is_scan=k == SCAN, event=ev)
