"""Configuration of the BEV accumulator (DESIGN §7 bev): window length, image geometry, crops, resets.

Presets:
- `paper`: 100 m × 100 m at 0.25 m/px = 400 × 400 px, the paper's geometry (its 300 × 300 training crops and
  12.5 m augmentation imply 0.25 m/px although its text says 0.4).
- `small` (the default, for CPU): the same 100 m at 0.5 m/px = 200 × 200 px. A CNN's cost scales with its
  input pixels, so 200 × 200 is a quarter of the paper's: a ResNet-18-like backbone at a quarter of its
  widths costs about 70 MFLOP there (inside the 50–100 MFLOP CPU budget of §7 gp), where at 400 × 400 it
  would need another 4× cut in width. At 0.5 m/px a pole or trunk (0.3–0.5 m) still marks a pixel with its
  full height (the pixel keeps the highest point), while 1 m/px would merge kerbs, hedges and walls that
  the place recogniser lives on; training crops are then 150 × 150 (the paper's 300/400 ratio).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from common.config import ServiceConfig

Preset = Literal["paper", "small"]
PRESETS: dict[str, dict[str, float]] = {
    "paper": {"size_m": 100.0, "resolution_m": 0.25},
    "small": {"size_m": 100.0, "resolution_m": 0.5},
}


class BevConfig(ServiceConfig):
    """How k scans become one height image centred on the robot (base_link: x forward, y left, z up)."""

    preset: Preset = Field(default="small", description="named geometry; explicit size_m/resolution_m win")
    k: int = Field(default=10, ge=1, le=1000, description="scans superimposed (the newest k)")
    size_m: float = Field(default=100.0, gt=0, description="side of the square window (m), centred on the robot")
    resolution_m: float = Field(default=0.5, gt=0, description="metres per pixel")
    z_min_m: float = Field(default=-2.0, description="lowest z (m, base_link) drawn: level 1")
    z_max_m: float = Field(default=8.0, description="highest z (m, base_link) drawn: level 255 (paper: 10 m)")
    min_range_m: float = Field(default=1.0, ge=0, description="drop points nearer than this horizontally (the robot)")
    max_range_m: float = Field(default=80.0, gt=0, description="drop points farther than this horizontally (m)")
    max_gap_s: float = Field(default=1.0, gt=0, description="a longer time between scans resets the window")
    max_jump_m: float = Field(default=5.0, gt=0, description="a longer odometry step between scans resets it (m)")

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: object) -> object:
        # the preset fills in the geometry it names; values given explicitly win
        if isinstance(data, dict):
            name = data.get("preset", "small")
            if name in PRESETS:
                data = {**PRESETS[name], **data}
        return data

    @model_validator(mode="after")
    def _check(self) -> BevConfig:
        if self.z_max_m <= self.z_min_m:
            raise ValueError(f"z_max_m ({self.z_max_m}) must exceed z_min_m ({self.z_min_m})")
        if self.max_range_m <= self.min_range_m:
            raise ValueError(f"max_range_m ({self.max_range_m}) must exceed min_range_m ({self.min_range_m})")
        px = self.size_m / self.resolution_m
        if abs(px - round(px)) > 1e-6 or round(px) < 2 or round(px) > 8192:
            raise ValueError(f"size_m / resolution_m must be a whole number of pixels in 2..8192, "
                             f"found {self.size_m} / {self.resolution_m} = {px:g}")
        return self

    @classmethod
    def from_preset(cls, name: Preset, **overrides: object) -> BevConfig:
        """The named preset's geometry, then `overrides` (pydantic ValidationError on bad values)."""
        return cls.model_validate({"preset": name, **overrides})

    @property
    def pixels(self) -> int:
        """Image side H = W in pixels."""
        return round(self.size_m / self.resolution_m)


class BevServiceConfig(ServiceConfig):
    """`hyloc bev`: the accumulator plus how the node pairs scans with odometry."""

    odom_wait_s: float = Field(default=0.5, ge=0, description="wait this long for odometry at a scan's stamp")
    bev: BevConfig = Field(default_factory=BevConfig)
