"""Configuration of `hyloc replay nclt|mcap`: the timing core's settings plus the source and the node's."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from services.replayer.core import ReplayTimingConfig


class ReplayConfig(ReplayTimingConfig):
    """Every flag of `hyloc replay`, so --dump-config shows it and --config FILE sets it."""

    source: Literal["nclt", "mcap"] = Field("nclt", description="what to replay")
    file: str | None = Field(None, description="mcap: the recording")
    data: str | None = Field(None, description="nclt: the NCLT root (any layout of NCLT_FORMAT.md)")
    session: str | None = Field(None, description="nclt: the session date, e.g. 2012-02-12")
    wait_subscribers_s: float = Field(5.0, ge=0, description="wait this long for a subscriber before starting")
    lockstep: bool = Field(False, description="publish the next scan only after the mcl/pose of the previous one "
                                              "(as fast as the slowest service: rate is then max)")
    lockstep_timeout_s: float = Field(10.0, gt=0, description="under lockstep, go on after this long without a pose")
    progress: bool = Field(True, description="show a progress bar")

    @model_validator(mode="before")
    @classmethod
    def _lockstep_is_max_rate(cls, data: Any) -> Any:
        # lockstep paces by the slowest service: a wall-clock rate on top would only slow it down
        if isinstance(data, dict) and data.get("lockstep"):
            data = {**data, "rate": None}
        return data

    @model_validator(mode="after")
    def _inputs_of_the_source(self) -> ReplayConfig:
        need = ("file",) if self.source == "mcap" else ("data", "session")
        missing = [k for k in need if not getattr(self, k)]
        if missing:
            raise ValueError(f"replay {self.source} needs {' and '.join(missing)}")
        return self
