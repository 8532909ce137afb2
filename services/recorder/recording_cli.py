"""`hyloc recording recover|info`: tools for MCAP recordings."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from common.cli_support import add_common_arguments, run_main
from common.recording import recording_summary, recover_recording


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc recording", description="Tools for hyloc MCAP recordings.")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("recover", help="rebuild a finished, indexed MCAP from a truncated one",
                       description="Copy every complete chunk of BROKEN (e.g. the file of a recorder that "
                                   "was killed) into FIXED, with summary, statistics and indexes. "
                                   "Messages keep their bytes, order, times and channels.")
    r.add_argument("broken")
    r.add_argument("fixed")
    add_common_arguments(r)
    i = sub.add_parser("info", help="message counts per key and time span of a finished recording")
    i.add_argument("file")
    i.add_argument("--json", action="store_true", help="print JSON")
    add_common_arguments(i)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.dump_config:
        print("{}")
        return 0
    if args.cmd == "recover":
        rep = recover_recording(args.broken, args.fixed)
        state = "complete (nothing was lost)" if rep.complete else f"truncated input ({rep.error})"
        print(f"recovered {rep.messages} messages on {rep.channels} channels -> {args.fixed}; {state}")
        return 0
    s = recording_summary(args.file)
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        span = (s["message_end_time"] - s["message_start_time"]) / 1e9
        print(f"{args.file}: {s['message_count']} messages, {s['channel_count']} channels, {span:.1f} s")
        for k, n in sorted(s["per_topic"].items()):
            print(f"  {k}: {n}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
