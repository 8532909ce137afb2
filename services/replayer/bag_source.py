"""ROS bag source of the replayer: a bag's PointCloud2 and Odometry (and ground truth) as the NCLT source's items.

The bag is read as a `common.rosbag_session.RosbagSession` (scans in base_link, T_odom_base and T_map_base
interpolated at every scan's header stamp), then played by the NCLT source's schedule, so the order is the same
(DESIGN §4): every odometry message of the bag, then at each scan's stamp an odometry sample, the ground truth
and the scan; and --lockstep, --rate, --start/--end, --loop and kidnaps (services/replayer/kidnap.py) work alike.
Without a ground-truth topic nothing is published on `ground_truth`.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from common import topics
from common.nclt import NcltSession
from common.rosbag_session import RosbagSession
from services.replayer.kidnap import PlayedSequence, play_sequence
from services.replayer.nclt_source import GT, NcltSource


def bag_plan(session: RosbagSession) -> PlayedSequence:
    """The bag played as it is (no kidnap): one segment, nothing shifted or re-based."""
    return play_sequence(session.stamps_ns, session.T_odom_base, plan_ground_truth(session))


def plan_ground_truth(session: RosbagSession) -> np.ndarray:
    """The T_map_base column the kidnap planner carries: the bag's ground truth, or, without one, the odometry
    (the planner needs a column; its items are removed, so it is never published)."""
    return session.T_odom_base if session.T_map_base is None else session.T_map_base


class BagSource(NcltSource):
    """NcltSource over a RosbagSession; the session offers every attribute NcltSource reads (stamps_ns,
    T_odom_base, odometry.stamps_ns/T/cov, scan(i).points_base/intensity/laser_id, date)."""

    def __init__(self, session: RosbagSession, robot: str = topics.DEFAULT_ROBOT,
                 plan: PlayedSequence | None = None) -> None:
        super().__init__(cast(NcltSession, session), robot, plan if plan is not None else bag_plan(session))
        self.bag = session
        if session.T_map_base is None:  # no ground truth in the bag: its items go
            keep = self.kinds != GT
            self.stamps, self.kinds, self.index = self.stamps[keep], self.kinds[keep], self.index[keep]
        self.kind = "bag"
        self.label = str(session.path)

    def describe(self) -> str:
        s, t = self.bag, self.bag.topics
        skipped = {k: v for k, v in s.skipped.items() if v}
        jumps = len(self.plan.jumps)
        return (f"bag {s.path}: {len(s)} scans on {t.points} ({s.duration_s:.0f} s), odometry {t.odom} "
                f"({len(s.odometry)} messages), ground truth {t.gt or 'none'}"
                f"{f', skipped {skipped}' if skipped else ''}"
                f"{f'; kidnapped {jumps} times, {len(self.plan.scan_index)} scans played' if jumps else ''}")
