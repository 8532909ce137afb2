"""`hyloc replay nclt|mcap|bag`: play an NCLT session, an MCAP recording or a ROS bag onto the bus."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from services.replayer.config import ReplayConfig, parse_kidnap
from services.replayer.core import parse_rate

if TYPE_CHECKING:  # the bag source (rosbags) is imported only when a bag is replayed
    from services.replayer.bag_source import BagSource


def _kidnap_arg(text: str) -> tuple[float, float]:
    try:
        return parse_kidnap(text)
    except ValueError as e:  # argparse shows an ArgumentTypeError's own message
        raise argparse.ArgumentTypeError(str(e)) from None


def _add_timing(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("timing")
    g.add_argument("--rate", type=parse_rate, metavar="R|max",
                   help="playback speed: 1.0 = real time (default), 2 = twice as fast, max = as fast as "
                        "the bus takes it")
    g.add_argument("--start", type=float, metavar="S", help="start S seconds after the first message")
    g.add_argument("--end", type=float, metavar="S", help="stop S seconds after the first message")
    g.add_argument("--loop", action="store_true", default=None, help="start again at the end")
    g.add_argument("--wait-subscribers", type=float, metavar="S",
                   help="wait up to S seconds for a subscriber before starting (default 5)")
    g.add_argument("--lockstep", action="store_true", default=None,
                   help="publish the next scan only after the mcl/pose of the previous one arrived (as fast as "
                        "the slowest service; ignores --rate); the messages between two scans go out at once")
    g.add_argument("--lockstep-timeout", type=float, metavar="S",
                   help="under --lockstep, go on after S seconds without a pose (default 10)")
    g.add_argument("--no-progress", action="store_false", dest="progress", default=None, help="no progress bar")


def _add_kidnap(p: argparse.ArgumentParser) -> None:
    k = p.add_argument_group("kidnapping (DESIGN §6: stamps stay monotonic, odometry continuous; each jump is "
                             "announced only in replay/status events; --start/--end then count on the played clock)")
    k.add_argument("--kidnap", type=_kidnap_arg, nargs="+", action="extend", metavar="AT_S:TO_S",
                   help="at AT_S seconds after the first scan, jump to the scan at TO_S (repeatable)")
    k.add_argument("--kidnap-every", type=float, metavar="S",
                   help="also jump every S seconds of play since the previous jump, to a target drawn "
                        "uniformly later in the session")
    k.add_argument("--kidnap-seed", type=int, metavar="N", help="seed of the --kidnap-every targets (default 0)")
    k.add_argument("--kidnap-min-jump", type=float, metavar="S",
                   help="a --kidnap-every jump skips at least S seconds (default 10)")


def _add_bag(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    b = sub.add_parser("bag", help="replay a ROS 1 or ROS 2 bag (your own robot)",
                       description="Publish a bag's sensor_msgs/PointCloud2 scans on lidar/points, its "
                                   "nav_msgs/Odometry on odom (every message, and once at each scan's header stamp "
                                   "before the scan, interpolated), ground truth at each scan's stamp when --gt is "
                                   "given, and replay/status: the NCLT replay's order, so lockstep, rates and "
                                   "kidnaps work alike. Reads ROS 2 bags (a directory with metadata.yaml; MCAP or "
                                   "SQLite3 storage) and ROS 1 .bag files. Example: hyloc replay bag run.bag "
                                   "--points /velodyne_points --odom /odom --gt /ground_truth --lockstep")
    b.add_argument("bag", nargs="?", metavar="BAG", help="ROS 1 .bag file or ROS 2 bag directory")
    b.add_argument("--points", metavar="TOPIC", help="sensor_msgs/PointCloud2 topic (required)")
    b.add_argument("--odom", metavar="TOPIC", help="nav_msgs/Odometry topic: T_odom_base (required)")
    b.add_argument("--gt", metavar="TOPIC",
                   help="ground truth T_map_base: nav_msgs/Odometry, geometry_msgs/PoseStamped or "
                        "PoseWithCovarianceStamped (optional; for evaluation only)")
    b.add_argument("--T-base-lidar", dest="T_base_lidar", type=float, nargs=6,
                   metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
                   help="the cloud's frame in base_link (m, rad); default: the points are in base_link")
    b.add_argument("--topics", nargs="+", metavar="K", help="key expressions to replay (default: all)")
    _add_kidnap(b)
    _add_timing(b)
    add_bus_arguments(b)
    add_common_arguments(b)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc replay",
        description="Replay data onto the bus through one timing core: an NCLT session (real or "
                    "simulated) or a ROS bag as lidar/points, odom, ground_truth and replay/status, or an MCAP "
                    "recording byte-identical on its recorded keys.")
    sub = p.add_subparsers(dest="source", required=True)
    m = sub.add_parser("mcap", help="replay an MCAP recording",
                       description="Publish every recorded message on its recorded key, byte-identical, "
                                   "paced by the recorded receive times. Example: "
                                   "hyloc replay mcap run.mcap --rate max --topics 'hyloc/*/lidar/**'")
    m.add_argument("file", nargs="?", help="MCAP recording (hyloc record)")
    m.add_argument("--topics", nargs="+", metavar="K", help="key expressions to replay (default: all)")
    m.add_argument("--verify", action="store_true", default=None,
                   help="check every chunk's CRC before the bus opens, so a damaged chunk fails before anything "
                        "is published (costs one extra read of the file; without it the chunks before a damaged "
                        "one go out first)")
    _add_timing(m)
    add_bus_arguments(m)
    add_common_arguments(m)
    n = sub.add_parser("nclt", help="replay an NCLT session (real or simulated)",
                       description="Publish a session's scans on lidar/points, odometry on odom (100 Hz, "
                                   "and once at each scan's stamp before the scan), ground truth at each "
                                   "scan's stamp (before the scan), and replay/status.")
    n.add_argument("--data", metavar="DIR", help="NCLT root (any layout of NCLT_FORMAT.md; required)")
    n.add_argument("--session", metavar="D", help="session date, e.g. 2012-02-12 (required)")
    n.add_argument("--topics", nargs="+", metavar="K", help="key expressions to replay (default: all)")
    _add_kidnap(n)
    _add_timing(n)
    add_bus_arguments(n)
    add_common_arguments(n)
    _add_bag(sub)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(ReplayConfig, args, {
        "source": args.source, "file": getattr(args, "file", None), "data": getattr(args, "data", None),
        "session": getattr(args, "session", None), "rate": args.rate, "start_s": args.start, "end_s": args.end,
        "loop": args.loop, "topics": args.topics, "wait_subscribers_s": args.wait_subscribers,
        "lockstep": args.lockstep, "lockstep_timeout_s": args.lockstep_timeout, "progress": args.progress,
        "kidnap": getattr(args, "kidnap", None), "kidnap_every_s": getattr(args, "kidnap_every", None),
        "kidnap_seed": getattr(args, "kidnap_seed", None), "kidnap_min_jump_s": getattr(args, "kidnap_min_jump", None),
        "bag": getattr(args, "bag", None), "points": getattr(args, "points", None),
        "odom": getattr(args, "odom", None), "gt": getattr(args, "gt", None),
        "T_base_lidar": getattr(args, "T_base_lidar", None), "verify": getattr(args, "verify", None)})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    from services.replayer.node import ReplaySource, run_replay

    source: ReplaySource
    if cfg.source == "bag":
        source = _bag_source(cfg, bus_cfg.robot)
    elif cfg.source == "mcap":  # opened before the bus: a bad input fails without touching it
        from services.replayer.mcap_source import McapSource
        assert cfg.file is not None  # ReplayConfig's validator
        source = McapSource(cfg.file, verify=cfg.verify)
    else:
        from common.nclt import NcltSession
        from services.replayer.nclt_source import NcltSource
        assert cfg.data is not None and cfg.session is not None
        session = NcltSession.open(cfg.data, cfg.session)
        plan = None
        if cfg.kidnaps:  # planned before the bus: a jump beyond the session fails without touching it
            from services.replayer.kidnap import kidnapped_sequence
            plan = kidnapped_sequence(session.stamps_ns, session.T_odom_base, session.T_map_base,
                                      at_to_s=cfg.kidnap, every_s=cfg.kidnap_every_s,
                                      min_jump_s=cfg.kidnap_min_jump_s, seed=cfg.kidnap_seed)
        source = NcltSource(session, bus_cfg.robot, plan)
    return run_replay(cfg, bus_cfg, source)


def _bag_source(cfg: ReplayConfig, robot: str) -> BagSource:
    """The bag opened and planned before the bus: a bad bag, topic or jump fails without touching it."""
    from common.rosbag_session import BagTopics, RosbagSession, pose6_to_matrix
    from services.replayer.bag_source import BagSource, plan_ground_truth

    assert cfg.bag is not None and cfg.points is not None and cfg.odom is not None  # ReplayConfig's validator
    T_base_lidar = None if cfg.T_base_lidar is None else pose6_to_matrix(cfg.T_base_lidar, "--T-base-lidar")
    session = RosbagSession(cfg.bag, BagTopics(cfg.points, cfg.odom, cfg.gt, T_base_lidar))
    plan = None
    if cfg.kidnaps:
        from services.replayer.kidnap import kidnapped_sequence
        plan = kidnapped_sequence(session.stamps_ns, session.T_odom_base, plan_ground_truth(session),
                                  at_to_s=cfg.kidnap, every_s=cfg.kidnap_every_s,
                                  min_jump_s=cfg.kidnap_min_jump_s, seed=cfg.kidnap_seed)
    return BagSource(session, robot, plan)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
