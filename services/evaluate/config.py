"""Configuration of `hyloc evaluate`: every flag, so --dump-config shows it and the results record it."""

from __future__ import annotations

from pydantic import Field

from common.config import ServiceConfig


class System1EvalConfig(ServiceConfig):
    """`hyloc evaluate system1`: System 1 alone on the test sessions (Table I, Fig. 4)."""

    data: str | None = Field(None, description="NCLT root (real or simulated)")
    split: str | None = Field(None, description="split file (null: the shipped paper split)")
    model: str | None = Field(None, description="trained System 1 model (hyloc gp train)")
    out: str | None = Field(None, description="output folder: table1.json, table1.md, PNGs")
    stride: int = Field(1, ge=1, description="evaluate every stride-th scan of each test session")
    cache: str | None = Field(None, description="BEV frame cache folder (null: bev_cache/ beside the model)")
    batch: int = Field(64, ge=1, description="frames per forward pass")
    threads: int = Field(1, ge=1, description="torch CPU threads")
    progress: bool = Field(True, description="show progress")
