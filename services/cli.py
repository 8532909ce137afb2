"""`hyloc`: one console script that dispatches to every service's and tool's main.

Each entry names the module whose `main(argv)` runs the command, so `hyloc X ...` and
`python -m services.X ...` are the same program. Modules are imported only when their
command runs: `hyloc status` must not pay for importing torch.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Sequence

#: command -> (module with main(argv), one-line description)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("services.demo.__main__", "the whole job on the built-in world (see README)"),
    "status": ("services.status.__main__", "live services (liveliness tokens) and message rates per key"),
    "sim": ("services.sim.__main__", "write simulated NCLT-format sessions of a synthetic campus"),
    "router": ("services.router.__main__", "local Zenoh router (the rendezvous on one machine)"),
    "record": ("services.recorder.__main__", "record bus keys to an MCAP file, bytes as received"),
    "recording": ("services.recorder.recording_cli", "recording tools: recover a truncated MCAP, info"),
    "replay": ("services.replayer.__main__", "replay an NCLT session or an MCAP recording onto the bus"),
    "bev": ("services.bev.__main__", "accumulate scans into bird's-eye-view images"),
    "gp": ("services.gp.__main__", "System 1: train or serve the deep-kernel GP pose predictor"),
    "mcl": ("services.mcl.__main__", "System 2: NDT Monte Carlo localisation filter"),
    "map": ("services.map.__main__", "build or inspect the NDT map of the training sessions"),
    "evaluate": ("services.evaluate.__main__", "the paper's evaluation protocol (Tables I and II)"),
    "export": ("services.export.__main__", "export recordings (Foxglove MCAP, TUM trajectories)"),
    "foxglove": ("services.foxglove.__main__", "live Foxglove WebSocket bridge on 127.0.0.1"),
}


def available() -> dict[str, tuple[str, str]]:
    """The commands whose module exists in this installation."""
    out = {}
    for name, (mod, desc) in COMMANDS.items():
        try:
            found = importlib.util.find_spec(mod) is not None
        except ModuleNotFoundError:
            found = False
        if found:
            out[name] = (mod, desc)
    return out


def usage() -> str:
    cmds = available()
    width = max((len(c) for c in cmds), default=8)
    lines = [
        "usage: hyloc COMMAND [options]   (hyloc COMMAND --help for each)",
        "",
        "hyloc localises a lidar robot in a large map: a deep-kernel GP predicts a pose",
        "distribution from a bird's-eye view (System 1) that seeds NDT Monte Carlo",
        "localisation (System 2). Services talk over Eclipse Zenoh; everything is recorded to MCAP.",
        "",
        "commands:",
    ]
    lines += [f"  {c.ljust(width)}  {d}" for c, (_, d) in cmds.items()]
    lines += ["", "Bus commands take --connect/--listen/--mode/--bus-config/--cfg/--robot (or $HYLOC_CONNECT,",
              "$HYLOC_LISTEN, $ZENOH_CONFIG); every command takes --config FILE and --dump-config."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    cmds = available()
    if name not in cmds:
        print(f"hyloc: error: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(cmds[name][0])
    rc: int = module.main(rest)
    return rc


if __name__ == "__main__":
    sys.exit(main())
