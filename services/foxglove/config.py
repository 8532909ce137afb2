"""Configuration of the live Foxglove bridge."""

from __future__ import annotations

from pydantic import Field

from common.config import ServiceConfig
from common.foxglove_channels import FoxgloveViewConfig


class FoxgloveBridgeConfig(ServiceConfig):
    host: str = Field(default="127.0.0.1", description="WebSocket server address (loopback unless changed)")
    port: int = Field(default=8765, ge=0, le=65535, description="WebSocket port (0: any free port, printed on start)")
    map: str | None = Field(default=None, description="NDT map file (.npz) drawn as a SceneUpdate on /hyloc/map")
    map_period_s: float = Field(default=5.0, gt=0,
                                description="re-send the map this often, so a client that connects later sees it")
    queue_messages: int = Field(default=256, ge=8, description="bus samples queued before drops are counted")
    view: FoxgloveViewConfig = Field(default_factory=FoxgloveViewConfig)
