"""Configuration of `hyloc replay nclt|mcap|bag`: the timing core's settings plus the source and the node's."""

from __future__ import annotations

import itertools
import math
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from services.replayer.core import ReplayTimingConfig


class ReplayConfig(ReplayTimingConfig):
    """Every flag of `hyloc replay`, so --dump-config shows it and --config FILE sets it."""

    source: Literal["nclt", "mcap", "bag"] = Field(default="nclt", description="what to replay")
    file: str | None = Field(default=None, description="mcap: the recording")
    verify: bool = Field(default=False, description="mcap: check every chunk's CRC before the bus opens (one extra "
                                                    "read of the file), so a damaged chunk fails before anything "
                                                    "is published")
    bag: str | None = Field(default=None, description="bag: a ROS 1 .bag file or a ROS 2 bag directory (MCAP or "
                                                       "SQLite3 storage)")
    points: str | None = Field(default=None, description="bag: the sensor_msgs/PointCloud2 topic")
    odom: str | None = Field(default=None, description="bag: the nav_msgs/Odometry topic (T_odom_base)")
    gt: str | None = Field(default=None, description="bag: the ground-truth topic (nav_msgs/Odometry, "
                                                     "geometry_msgs/PoseStamped or PoseWithCovarianceStamped: "
                                                     "T_map_base); null: no ground_truth is published")
    T_base_lidar: list[float] | None = Field(
        default=None, min_length=6, max_length=6,
        description="bag: the cloud's frame in base_link as x y z roll pitch yaw (m, rad); null: the points "
                    "are taken as base_link")
    data: str | None = Field(default=None, description="nclt: the NCLT root (any layout of NCLT_FORMAT.md)")
    session: str | None = Field(default=None, description="nclt: the session date, e.g. 2012-02-12")
    wait_subscribers_s: float = Field(default=5.0, ge=0,
                                      description="wait this long for a subscriber before starting")
    lockstep: bool = Field(default=False,
                           description="publish the next scan only after the mcl/pose of the previous one "
                                       "(as fast as the slowest service: rate is then max)")
    lockstep_timeout_s: float = Field(default=10.0, gt=0,
                                      description="under lockstep, go on after this long without a pose")
    progress: bool = Field(default=True, description="show a progress bar")
    kidnap: list[tuple[float, float]] = Field(
        default_factory=list, description="nclt, bag: kidnap jumps [AT_S, TO_S] (--kidnap AT_S:TO_S), seconds from the "
                                          "session's first scan: at AT_S the replay jumps to the scan at TO_S")
    kidnap_every_s: float | None = Field(default=None, gt=0,
                                         description="nclt, bag: also kidnap every S seconds of play since the "
                                                     "previous jump (--kidnap-every)")
    kidnap_seed: int = Field(default=0, ge=0, description="nclt: seed of the --kidnap-every targets (--kidnap-seed)")
    kidnap_min_jump_s: float = Field(default=10.0, ge=0,
                                     description="nclt, bag: a --kidnap-every jump skips at least this many seconds "
                                                 "(--kidnap-min-jump)")

    @field_validator("kidnap", mode="before")
    @classmethod
    def _kidnap_pairs(cls, v: Any) -> Any:
        # "AT:TO" strings as on the command line, or [AT, TO] pairs as --dump-config writes them
        if isinstance(v, list):
            return [parse_kidnap(e) if isinstance(e, str) else e for e in v]
        return v

    @field_validator("kidnap")
    @classmethod
    def _kidnap_plan(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for at, to in v:
            if not (math.isfinite(at) and math.isfinite(to)) or at <= 0:
                raise ValueError(f"--kidnap {at:g}:{to:g}: the jump must be a finite time after the first scan (> 0 s)")
            if to <= at:
                raise ValueError(f"--kidnap {at:g}:{to:g}: the target ({to:g} s) must be after the jump ({at:g} s)")
        pairs = sorted(v)
        for (a0, t0), (a1, t1) in itertools.pairwise(pairs):
            if a1 <= t0:
                raise ValueError(f"--kidnap {a0:g}:{t0:g} and {a1:g}:{t1:g} overlap: a jump must come after the "
                                 f"previous target")
        return pairs

    @model_validator(mode="before")
    @classmethod
    def _lockstep_is_max_rate(cls, data: Any) -> Any:
        # lockstep paces by the slowest service: a wall-clock rate on top would only slow it down
        if isinstance(data, dict) and data.get("lockstep"):
            data = {**data, "rate": None}
        return data

    @model_validator(mode="after")
    def _inputs_of_the_source(self) -> ReplayConfig:
        need = {"mcap": ("file",), "nclt": ("data", "session"), "bag": ("bag", "points", "odom")}[self.source]
        missing = [k for k in need if not getattr(self, k)]
        if missing:
            raise ValueError(f"replay {self.source} needs {' and '.join(missing)}")
        if self.source == "mcap" and (self.kidnap or self.kidnap_every_s is not None):
            raise ValueError("--kidnap/--kidnap-every: only replay nclt and bag kidnap (a recording replays as "
                             "recorded)")
        if self.verify and self.source != "mcap":
            raise ValueError(f"verify: only replay mcap checks its file's chunks up front, found source {self.source}")
        return self

    @property
    def kidnaps(self) -> bool:
        return bool(self.kidnap) or self.kidnap_every_s is not None


def parse_kidnap(text: str) -> tuple[float, float]:
    """`AT_S:TO_S` (seconds from the session's first scan) -> (at_s, to_s); ValueError otherwise."""
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return float(a), float(b)
    except ValueError:
        raise ValueError(f"--kidnap: expected AT_S:TO_S (e.g. 20:65), found {text!r}") from None
