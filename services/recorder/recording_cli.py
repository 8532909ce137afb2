"""`hyloc recording recover|info`: tools for MCAP recordings."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from common.cli_support import add_common_arguments, maybe_dump, resolve_config, run_main
from common.recording import recording_summary, recover_recording
from services.recorder.config import RecordingToolConfig


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc recording", description="Tools for hyloc MCAP recordings.")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("recover", help="rebuild a finished, indexed MCAP from a truncated one",
                       description="Copy every complete chunk of BROKEN (e.g. the file of a recorder that "
                                   "was killed) into FIXED, with summary, statistics and indexes. "
                                   "Messages keep their bytes, order, times and channels.")
    r.add_argument("broken", nargs="?", help="the truncated MCAP")
    r.add_argument("fixed", nargs="?", help="the finished MCAP to write")
    add_common_arguments(r)
    i = sub.add_parser("info", help="message counts per key and time span of a finished recording")
    i.add_argument("file", nargs="?", help="a finished recording")
    i.add_argument("--json", action="store_true", default=None, help="print JSON")
    add_common_arguments(i)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(RecordingToolConfig, args, {
        "cmd": args.cmd, "broken": getattr(args, "broken", None), "fixed": getattr(args, "fixed", None),
        "file": getattr(args, "file", None), "json_output": getattr(args, "json", None)})
    if maybe_dump(cfg, args):
        return 0
    if cfg.cmd == "recover":
        assert cfg.broken and cfg.fixed  # the config's validator
        rep = recover_recording(cfg.broken, cfg.fixed)
        state = "complete (nothing was lost)" if rep.complete else f"truncated input ({rep.error})"
        print(f"recovered {rep.messages} messages on {rep.channels} channels -> {cfg.fixed}; {state}")
        return 0
    assert cfg.file
    s = recording_summary(cfg.file)
    if cfg.json_output:
        print(json.dumps(s, indent=2))
    else:
        span = (s["message_end_time"] - s["message_start_time"]) / 1e9
        print(f"{cfg.file}: {s['message_count']} messages, {s['channel_count']} channels, {span:.1f} s")
        for k, n in sorted(s["per_topic"].items()):
            print(f"  {k}: {n}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
