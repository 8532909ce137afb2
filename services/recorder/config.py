"""Recorder configuration."""

from __future__ import annotations

from pydantic import Field, field_validator, model_validator

from common import topics
from common.config import ServiceConfig


class RecorderConfig(ServiceConfig):
    output: str = Field("recordings/hyloc.mcap", description="MCAP file to write")
    keys: list[str] = Field(default_factory=lambda: [topics.ALL_KEYS], description="key expressions")
    flush_interval_s: float = Field(0.5, gt=0, le=1.0, description="close the open chunk this often")
    chunk_size_bytes: int = Field(4 * 2**20, ge=4096)
    queue_messages: int = Field(100_000, ge=16, description="samples queued before drops are counted")
    queue_bytes: int = Field(2 * 2**30, ge=2**20, description="bytes queued before drops are counted")
    duration_s: float | None = Field(None, gt=0, description="stop after this long (default: until signalled)")

    @field_validator("keys")
    @classmethod
    def _non_empty(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("at least one key expression")
        return v


class RecordingToolConfig(ServiceConfig):
    """`hyloc recording recover|info`: its arguments, so --dump-config shows them and --config sets them."""

    cmd: str = Field("info", pattern="^(recover|info)$", description="recover or info")
    broken: str | None = Field(None, description="recover: the truncated MCAP to read")
    fixed: str | None = Field(None, description="recover: the finished MCAP to write")
    file: str | None = Field(None, description="info: the recording to describe")
    json_output: bool = Field(False, description="info: print JSON")

    @model_validator(mode="after")
    def _files_of_the_command(self) -> RecordingToolConfig:
        need = ("broken", "fixed") if self.cmd == "recover" else ("file",)
        missing = [k for k in need if not getattr(self, k)]
        if missing:
            raise ValueError(f"recording {self.cmd} needs {' and '.join(missing)}")
        return self
