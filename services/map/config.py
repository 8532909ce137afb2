"""Configuration of `hyloc map build|info`: every flag, so --dump-config shows it and --config FILE sets it."""

from __future__ import annotations

from pydantic import Field

from common.config import ServiceConfig
from common.ndt_map import NdtMapConfig


class MapBuildConfig(ServiceConfig):
    """`hyloc map build`: what to read and write, how to show it, and the map's own NdtMapConfig (the part the
    artifact records as its build config)."""

    data: str | None = Field(None, description="NCLT root to read the training sessions from (real or simulated)")
    split: str | None = Field(None, description="split file (null: the shipped paper split)")
    output: str | None = Field(None, description="map file to write (.npz)")
    png: bool = Field(True, description="write the PNG top view beside the map (MAP.png)")
    progress: bool = Field(True, description="show progress (a bar on a terminal, a line every 10 s in a log)")
    map: NdtMapConfig = Field(default_factory=NdtMapConfig)


class MapInfoConfig(ServiceConfig):
    """`hyloc map info`: the map file to verify and describe."""

    map_file: str | None = Field(None, description="the map file (.npz)")
