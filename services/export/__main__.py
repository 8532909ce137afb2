"""`hyloc export`: recordings into the formats other tools read.

  hyloc export foxglove IN.mcap OUT.mcap [--map MAP.npz]   Foxglove-typed channels (open OUT in the Foxglove app)
  hyloc export tum IN.mcap --key K OUT.txt                  a TUM trajectory of one key (for evo)
  hyloc export png FOXGLOVE.mcap OUT.png                    a top view of a Foxglove export
  hyloc export layout [-o foxglove/hyloc_layout.json]        the Foxglove layout for these channels
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.cli_support import add_common_arguments, maybe_dump, resolve_config, run_main
from common.log import get_logger
from services.export.config import ExportFoxgloveConfig, ExportLayoutConfig, ExportPngConfig, ExportTumConfig

log = get_logger("export")

FOXGLOVE_HELP = """\
Convert a hyloc recording (msgpack channels, as `hyloc record` writes them) into an MCAP of Foxglove-typed
protobuf channels (foxglove-sdk schemas): scans as PointCloud in base_link; the estimate's transform tree
map -> odom -> base_link on /tf and the ground truth's map -> gt/odom -> gt/base_link on /tf_ground_truth
(FrameTransform); estimate, ground truth and GP seed as PoseInFrame; particles as PosesInFrame; the BEV as
RawImage; the GP covariance as a SceneUpdate ellipsoid; mcl status changes and replay status as Log; with
--map, the NDT map's cells as a SceneUpdate on /hyloc/map. Messages are logged at their sensor stamps.
A message that fails to decode is counted and reported, never fatal. Open OUT in the Foxglove app with the
layout foxglove/hyloc_layout.json."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hyloc export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="format", required=True, metavar="FORMAT")
    f = sub.add_parser("foxglove", help="Foxglove-typed MCAP", description=FOXGLOVE_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("input", metavar="IN.mcap", help="hyloc recording")
    f.add_argument("output", metavar="OUT.mcap", help="Foxglove MCAP to write (replaced if it exists)")
    f.add_argument("--map", metavar="MAP.npz", help="NDT map to draw (SceneUpdate on /hyloc/map)")
    f.add_argument("--map-shape", choices=("cubes", "ellipsoids"), help="NDT cells as cubes (default) or ellipsoids")
    f.add_argument("--map-max-cells", type=int, metavar="N", help="decimate the map to N cells (default 20000)")
    f.add_argument("--robot", help="robot whose keys to export (default robot0)")
    add_common_arguments(f)
    t = sub.add_parser("tum", help="TUM trajectory of one key",
                       description="Write the poses of one key (mcl/pose, ground_truth, gp/seed, odom, tf/map_odom) "
                                   "as a TUM trajectory: `stamp_s x y z qx qy qz qw` per line, sorted by stamp; "
                                   "estimates and seeds at their scan's stamp, estimates without a pose "
                                   "(initialising) left out. Score with: evo_ape tum GT.txt EST.txt")
    t.add_argument("input", metavar="IN.mcap", help="hyloc recording")
    t.add_argument("--key", required=True, metavar="K", help="e.g. mcl/pose or ground_truth (or a full key)")
    t.add_argument("output", metavar="OUT.txt", help="trajectory file to write")
    t.add_argument("--robot", help="robot of a key given as a suffix (default robot0)")
    add_common_arguments(t)
    g = sub.add_parser("png", help="top view of a Foxglove export",
                       description="Draw the map cells, ground truth, estimate, GP seeds and particles of a "
                                   "Foxglove export (hyloc export foxglove --map ...) seen from above, decoded "
                                   "with the protobuf schemas in the file.")
    g.add_argument("input", metavar="FOXGLOVE.mcap", help="file written by `hyloc export foxglove`")
    g.add_argument("output", metavar="OUT.png", help="PNG to write")
    g.add_argument("--robot", help="robot whose topics to draw (default robot0)")
    g.add_argument("--title", help="figure title")
    add_common_arguments(g)
    lay = sub.add_parser("layout", help="the Foxglove layout file",
                         description="Write the Foxglove layout of hyloc's channels (3D panel with map, scan, "
                                     "particles and poses; the BEV image; the log). Import it in the app: "
                                     "Layouts -> Import from file.")
    lay.add_argument("-o", "--output", metavar="FILE.json", help="default foxglove/hyloc_layout.json")
    lay.add_argument("--robot", help="robot whose topics the panels show (default robot0)")
    add_common_arguments(lay)
    return p


def _main(argv: Sequence[str] | None) -> int:
    from services.export import files

    args = build_parser().parse_args(argv)
    if args.format == "foxglove":
        fcfg = resolve_config(ExportFoxgloveConfig, args, {
            "input": args.input, "output": args.output, "map": args.map, "robot": args.robot,
            "view": {"map_shape": args.map_shape, "map_max_cells": args.map_max_cells}})
        if maybe_dump(fcfg, args):
            return 0
        st = files.export_foxglove(fcfg)
        for key, n in sorted(st.bad_per_key.items()):
            log.warning("%s: %s: %d message(s) failed to decode, first: %s", fcfg.input, key, n, st.first_error[key])
        print(f"export foxglove: {st.converted} hyloc messages -> {sum(st.per_topic.values())} Foxglove messages "
              f"on {len(st.per_topic)} channels; failed to decode {st.bad}, skipped {st.skipped} "
              f"(other robots or foreign), unpaired with odometry {st.unpaired} -> {fcfg.output}", flush=True)
        print(files.stats_json(st), flush=True)
        return 0
    if args.format == "tum":
        tcfg = resolve_config(ExportTumConfig, args, {"input": args.input, "output": args.output, "key": args.key,
                                                      "robot": args.robot})
        if maybe_dump(tcfg, args):
            return 0
        ts = files.export_tum(tcfg)
        if ts.bad:
            log.warning("%s: %s: %d message(s) failed to decode, first: %s", tcfg.input,
                        files.full_key(tcfg.key, tcfg.robot), ts.bad, ts.first_error)
        print(f"export tum: {ts.poses} poses of {files.full_key(tcfg.key, tcfg.robot)} -> {tcfg.output} "
              f"({ts.without_pose} without a pose, {ts.other_schema} of another schema, failed to decode {ts.bad})",
              flush=True)
        return 0
    if args.format == "layout":
        lcfg = resolve_config(ExportLayoutConfig, args, {"output": args.output, "robot": args.robot})
        if maybe_dump(lcfg, args):
            return 0
        files.write_layout(lcfg)
        print(f"export layout: {lcfg.output}", flush=True)
        return 0
    pcfg = resolve_config(ExportPngConfig, args, {"input": args.input, "output": args.output, "robot": args.robot,
                                                  "title": args.title})
    if maybe_dump(pcfg, args):
        return 0
    drawn = files.export_png(pcfg)
    print(f"export png: {', '.join(f'{k} {v}' for k, v in drawn.items())} -> {pcfg.output}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
