"""The exporters' file side: read a recording, run a core, write the result. `__main__` parses the command
line; the cores (foxglove_core, tum_core, top_view) do the work."""

from __future__ import annotations

import json
from pathlib import Path

from common import topics
from common.errors import ConfigError, RecordingError
from common.foxglove_channels import ChannelSet, ConvertStats, FoxgloveConverter
from common.ndt_map import NdtMap
from common.recording import read_recording, recording_summary
from services.export.config import ExportFoxgloveConfig, ExportLayoutConfig, ExportPngConfig, ExportTumConfig
from services.export.foxglove_core import export_items
from services.export.foxglove_read import read_foxglove
from services.export.layout import layout_json
from services.export.top_view import collect, render
from services.export.tum_core import TumStats, trajectory, tum_text


def _distinct(src: Path, dst: Path) -> None:
    if dst.resolve() == src.resolve():
        raise ConfigError(f"{dst}: the output must differ from the input")


def export_foxglove(cfg: ExportFoxgloveConfig) -> ConvertStats:
    """Write the Foxglove MCAP of `cfg.input`; returns the converter's counts (failed decodes included). On an
    error nothing is left at `cfg.output`."""
    import foxglove  # the Rust extension only for the commands that use it

    src, dst = Path(cfg.input), Path(cfg.output)
    _distinct(src, dst)
    recording_summary(src)  # a missing, corrupt or unfinished input fails here, before the output exists
    ndt_map = NdtMap.load(cfg.map) if cfg.map else None
    converter = FoxgloveConverter(cfg.view, cfg.robot)
    ctx = foxglove.Context()
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        writer = foxglove.open_mcap(dst, allow_overwrite=True, context=ctx)
    except Exception as e:  # the SDK raises its own FoxgloveError; mkdir an OSError
        raise RecordingError(f"{dst}: cannot create the Foxglove MCAP ({e})") from e
    channels = ChannelSet(ctx, converter.channels())
    ok = False
    try:
        for item in export_items(read_recording(src), converter, ndt_map):
            channels.log([item])
        st = converter.stats
        writer.write_metadata("hyloc.export", {
            "source": str(src), "map": str(cfg.map or ""), "robot": cfg.robot, "converted": str(st.converted),
            "failed_to_decode": str(st.bad), "skipped": str(st.skipped), "config": cfg.model_dump_json()})
        ok = True
    finally:
        channels.close()
        writer.close()
        if not ok:
            dst.unlink(missing_ok=True)
    return converter.stats


def full_key(key: str, robot: str) -> str:
    """`mcl/pose` -> `hyloc/<robot>/mcl/pose`; a full `hyloc/...` key is kept."""
    return key if key.startswith(topics.ROOT + "/") else topics.key(key.strip("/"), robot)


def export_tum(cfg: ExportTumConfig) -> TumStats:
    """Write the TUM trajectory of one key; ConfigError naming the recording's keys when it has no such key or
    no pose on it."""
    src, dst = Path(cfg.input), Path(cfg.output)
    _distinct(src, dst)
    key = full_key(cfg.key, cfg.robot)
    keys = sorted(recording_summary(src)["per_topic"])
    if key not in keys:
        raise ConfigError(f"{src}: --key {cfg.key}: expected one of the recording's keys {keys}, found {key!r}")
    stats = TumStats()
    traj = trajectory(read_recording(src, keys=[key]), stats)
    if stats.poses == 0:
        raise ConfigError(f"{src}: {key}: no pose to export (schemas {sorted(stats.schemas)}, "
                          f"{stats.without_pose} without a pose, {stats.other_schema} of another schema, "
                          f"{stats.bad} undecodable)")
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_text(tum_text(traj))
    except OSError as e:
        raise RecordingError(f"{dst}: cannot write the trajectory ({e.strerror})") from e
    return stats


def export_png(cfg: ExportPngConfig) -> dict[str, int]:
    """Render the top view of a Foxglove export; returns what it drew."""
    src, dst = Path(cfg.input), Path(cfg.output)
    _distinct(src, dst)
    view = collect(read_foxglove(src), cfg.robot)
    png = render(view, cfg.title)
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(png)
    except OSError as e:
        raise RecordingError(f"{dst}: cannot write the top view ({e.strerror})") from e
    return {"map_cells": len(view.map_xy), "ground_truth": len(view.gt), "estimate": len(view.estimate),
            "seeds": len(view.seeds), "particle_sets": len(view.particles)}


def write_layout(cfg: ExportLayoutConfig) -> None:
    dst = Path(cfg.output)
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_text(layout_json(cfg.robot))
    except OSError as e:
        raise ConfigError(f"{dst}: cannot write the layout ({e.strerror})") from e


def stats_json(stats: ConvertStats) -> str:
    return json.dumps({"converted": stats.converted, "foxglove_messages": stats.items, "failed_to_decode": stats.bad,
                       "skipped": stats.skipped, "unpaired": stats.unpaired, "per_topic": stats.per_topic,
                       "failed_per_key": stats.bad_per_key}, sort_keys=True)
