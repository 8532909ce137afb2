"""`hyloc replay nclt|mcap`: play an NCLT session or an MCAP recording onto the bus."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.bus import Bus, add_bus_arguments, bus_config_from_args
from common.cli_support import add_common_arguments, maybe_dump, resolve_config, run_main
from common.topics import key_matches
from services.replayer.core import ReplayTimingConfig, Timeline, parse_rate


def _add_timing(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("timing")
    g.add_argument("--rate", type=parse_rate, metavar="R|max",
                   help="playback speed: 1.0 = real time (default), 2 = twice as fast, max = as fast as "
                        "the bus takes it")
    g.add_argument("--start", type=float, metavar="S", help="start S seconds after the first message")
    g.add_argument("--end", type=float, metavar="S", help="stop S seconds after the first message")
    g.add_argument("--loop", action="store_true", default=None, help="start again at the end")
    g.add_argument("--wait-subscribers", type=float, default=5.0, metavar="S",
                   help="wait up to S seconds for a subscriber before starting (default 5)")
    g.add_argument("--lockstep", action="store_true",
                   help="publish the next scan only after the mcl/pose of the previous one arrived (as fast as "
                        "the slowest service; ignores --rate); the messages between two scans go out at once")
    g.add_argument("--lockstep-timeout", type=float, default=10.0, metavar="S",
                   help="under --lockstep, go on after S seconds without a pose (default 10)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc replay",
        description="Replay data onto the bus through one timing core: an NCLT session (real or "
                    "simulated) as lidar/points, odom, ground_truth and replay/status, or an MCAP "
                    "recording byte-identical on its recorded keys.")
    sub = p.add_subparsers(dest="source", required=True)
    m = sub.add_parser("mcap", help="replay an MCAP recording",
                       description="Publish every recorded message on its recorded key, byte-identical, "
                                   "paced by the recorded receive times. Example: "
                                   "hyloc replay mcap run.mcap --rate max --topics 'hyloc/*/lidar/**'")
    m.add_argument("file", help="MCAP recording (hyloc record)")
    m.add_argument("--topics", nargs="+", metavar="K", help="key expressions to replay (default: all)")
    _add_timing(m)
    add_bus_arguments(m)
    add_common_arguments(m)
    n = sub.add_parser("nclt", help="replay an NCLT session (real or simulated)",
                       description="Publish a session's scans on lidar/points, odometry on odom (100 Hz, "
                                   "and once at each scan's stamp before the scan), ground truth at each "
                                   "scan's stamp (before the scan), and replay/status.")
    n.add_argument("--data", required=True, metavar="DIR", help="NCLT root (any layout of NCLT_FORMAT.md)")
    n.add_argument("--session", required=True, metavar="D", help="session date, e.g. 2012-02-12")
    n.add_argument("--topics", nargs="+", metavar="K", help="key expressions to replay (default: all)")
    _add_timing(n)
    add_bus_arguments(n)
    add_common_arguments(n)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    timing = resolve_config(ReplayTimingConfig, args, {
        "rate": "max" if args.lockstep else args.rate, "start_s": args.start, "end_s": args.end,
        "loop": args.loop, "topics": args.topics})
    bus_cfg = bus_config_from_args(args)
    if maybe_dump(timing, args):
        return 0
    if args.source == "mcap":
        from services.replayer.mcap_source import McapSource
        src = McapSource(args.file)
        own_status = not any(k.endswith("/replay/status") for k in src.keys)
        with Bus("replayer", bus_cfg) as bus:
            from services.replayer.node import ReplayNode, summary_line
            node = ReplayNode(bus, source="mcap", session=str(args.file), total=src.total, rate=timing.rate,
                              publish_status=own_status)
            if args.lockstep:
                node.enable_lockstep(args.lockstep_timeout)
            print(f"replayer: {args.file} ({src.total} messages, {len(src.keys)} keys) at rate "
                  f"{timing.rate or 'max'} ({bus.endpoints()})", flush=True)
            replayed = [k for k in src.keys if timing.topics is None or any(key_matches(e, k) for e in timing.topics)]
            rc = node.run(Timeline(src, timing), wait_key=replayed[0] if replayed else None,
                          wait_s=args.wait_subscribers, progress=not args.no_progress)
            print(summary_line(node), flush=True)
            return rc
    from services.replayer.nclt_source import run_nclt_replay
    return run_nclt_replay(args, timing, bus_cfg)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
