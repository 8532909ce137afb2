"""Configuration of `hyloc status`."""

from __future__ import annotations

from pydantic import Field

from common.config import ServiceConfig


class StatusConfig(ServiceConfig):
    window_s: float = Field(2.0, gt=0, description="measure rates over this many seconds")
    watch: bool = Field(False, description="repeat every window until Ctrl-C")
    json_output: bool = Field(False, description="print one JSON object per window")
