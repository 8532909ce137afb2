"""Configs of the exporters (`hyloc export foxglove|tum|png`): their arguments, so --dump-config shows them and
--config FILE sets the rest."""

from __future__ import annotations

from pydantic import Field

from common import topics
from common.config import ServiceConfig
from common.foxglove_channels import FoxgloveViewConfig


class ExportFoxgloveConfig(ServiceConfig):
    input: str = Field(description="hyloc recording (MCAP, msgpack channels) to read")
    output: str = Field(description="Foxglove MCAP (protobuf channels) to write; replaced if it exists")
    map: str | None = Field(default=None, description="NDT map file (.npz) drawn as a SceneUpdate on /hyloc/map")
    robot: str = Field(default=topics.DEFAULT_ROBOT, description="export the keys hyloc/<robot>/...")
    view: FoxgloveViewConfig = Field(default_factory=FoxgloveViewConfig)


class ExportTumConfig(ServiceConfig):
    input: str = Field(description="hyloc recording (MCAP) to read")
    output: str = Field(description="TUM trajectory file to write (stamp_s x y z qx qy qz qw per line)")
    key: str = Field(description="key to export: a suffix such as mcl/pose or ground_truth, or a full key")
    robot: str = Field(default=topics.DEFAULT_ROBOT, description="robot of a key given as a suffix")


class ExportPngConfig(ServiceConfig):
    input: str = Field(description="Foxglove MCAP written by `hyloc export foxglove`")
    output: str = Field(description="PNG to write")
    robot: str = Field(default=topics.DEFAULT_ROBOT, description="robot whose topics to draw")
    title: str = Field(default="", description="figure title (default: a generic one)")


class ExportLayoutConfig(ServiceConfig):
    output: str = Field(default="foxglove/hyloc_layout.json", description="Foxglove layout file to write")
    robot: str = Field(default=topics.DEFAULT_ROBOT, description="robot whose topics the panels show")
