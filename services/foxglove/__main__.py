"""`hyloc foxglove`: the live Foxglove bridge: every hyloc key of one robot, as Foxglove-typed channels, over
foxglove-sdk's WebSocket server on 127.0.0.1."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.bus import add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from services.foxglove.config import FoxgloveBridgeConfig


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyloc foxglove",
        description="Serve the running pipeline to the Foxglove app: subscribes hyloc/<robot>/** and logs the "
                    "same Foxglove-typed channels as `hyloc export foxglove` (PointCloud, FrameTransform trees "
                    "of the estimate and the ground truth, PoseInFrame, PosesInFrame, RawImage, SceneUpdate, "
                    "Log) to a WebSocket server on 127.0.0.1:8765. In the app: Open connection -> Foxglove "
                    "WebSocket -> ws://127.0.0.1:8765, then import the layout foxglove/hyloc_layout.json.")
    p.add_argument("--port", type=int, metavar="P", help="WebSocket port (default 8765; 0: any free port)")
    p.add_argument("--host", metavar="ADDR", help="listen address (default 127.0.0.1)")
    p.add_argument("--map", metavar="MAP.npz", help="NDT map to draw (SceneUpdate on /hyloc/map, re-sent every 5 s)")
    p.add_argument("--map-shape", choices=("cubes", "ellipsoids"), help="NDT cells as cubes (default) or ellipsoids")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(FoxgloveBridgeConfig, args, {"port": args.port, "host": args.host, "map": args.map,
                                                      "view": {"map_shape": args.map_shape}})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    from services.foxglove.node import run_bridge
    return run_bridge(cfg, bus_cfg)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
