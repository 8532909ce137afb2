"""Configuration of the `hyloc mcl` service: the filter (MclConfig) plus how the node runs it."""

from __future__ import annotations

from pydantic import Field, field_validator, model_validator

from common.config import ServiceConfig
from services.mcl.config import MclConfig


class MclServiceConfig(ServiceConfig):
    map: str = Field("", description="NDT map file (hyloc map build)")
    expected_world_id: str | None = Field(None, description="refuse at start a map of another world_id (e.g. "
                                          "System 1's model's); None: any world")
    rng_seed: int = Field(0, description="seed of the filter's random generator (same seed, same poses)")
    pose: list[float] | None = Field(None, description="pose mode: x, y, z (m), yaw (rad) in map")
    seed_wait_s: float = Field(1.0, ge=0, description="gp/fixed: wait this long for the seed of each scan")
    seed_max_age_s: float = Field(1.0, ge=0, description="else use the newest seed at most this much older")
    odom_wait_s: float = Field(0.5, ge=0, description="wait this long for odometry at a scan's stamp")
    particles_every: int = Field(5, ge=1, description="publish mcl/particles every k-th update")
    particles_max: int = Field(200, ge=1, description="particles per mcl/particles message")
    filter: MclConfig = Field(default_factory=MclConfig)

    @field_validator("pose")
    @classmethod
    def _four(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and len(v) != 4:
            raise ValueError(f"pose is X,Y,Z,YAW (4 numbers), found {len(v)}")
        return v

    @model_validator(mode="after")
    def _pose_for_pose_mode(self) -> MclServiceConfig:
        self.check()
        return self

    def check(self) -> None:
        """The cross-field rules (also for a config whose nested filter was assigned to after validation)."""
        if self.filter.init == "pose" and self.pose is None:
            raise ValueError("filter.init pose (--init pose) needs pose (--pose X,Y,Z,YAW)")
