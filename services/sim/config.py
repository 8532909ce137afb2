"""Configuration of `hyloc sim`: one validated model, five presets.

A preset is a set of defaults (world size, path spacing, azimuth step, scans per session); a
`--config FILE` and the command-line flags override it, key by key. The effective config is
stored in `<out>/sim_world.json` so later tools know what they read. How a run reports (progress,
log level) is a separate `SimRunConfig`, the `run` section of a config file: it changes no output
byte, so it is not recorded.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, SerializerFunctionWrapHandler, model_serializer, model_validator

from common.config import ServiceConfig
from common.errors import ConfigError

PresetName = Literal["tiny", "small", "campus", "yard", "yard_tiny"]
LogLevel = Literal["debug", "info", "warning", "error"]


class YardConfig(ServiceConfig):
    """An open container yard (services/sim/yard.py): aisles on a regular grid, blocks of identical
    containers between them, identical high-mast lights, buildings only beyond the perimeter fence.
    The world's path_spacing_m is the spacing of the cross aisles (along x)."""

    row_aisle_spacing_m: float = Field(default=21.0, gt=8, description="spacing of the aisles along the rows (in y)")
    row_aisle_half_width_m: float = Field(default=2.5, gt=0.5, description="aisles along the rows (x)")
    cross_aisle_half_width_m: float = Field(default=4.0, gt=0.5, description="aisles across the rows (y)")
    block_clearance_m: float = Field(default=1.0, ge=0.3, description="containers keep this far from an aisle")
    container_lengths_m: tuple[float, float] = (12.19, 6.06)
    long_container_share: float = Field(default=0.7, ge=0, le=1, description="blocks of 40 ft (else 20 ft) boxes")
    container_width_m: float = Field(default=2.44, gt=1)
    container_height_m: float = Field(default=2.59, gt=1)
    bay_gap_m: float = Field(default=0.4, ge=0.05, description="between containers end to end")
    row_gap_m: float = Field(default=0.35, ge=0.05, description="between rows side by side")
    tier_probabilities: tuple[float, ...] = Field(default=(0.12, 0.3, 0.36, 0.22),
                                                  description="P(stack of 0, 1, 2, ... containers)")
    empty_block_share: float = Field(default=0.12, ge=0, le=0.9, description="cells left as open ground")
    moved_share: float = Field(default=0.08, ge=0, le=0.5, description="containers moved per session")
    net_change_share: float = Field(default=0.03, ge=0, le=0.3, description="max containers added/removed net")
    mast_height_m: float = Field(default=22.0, gt=2, description="high-mast lights at every aisle crossing")
    fence_margin_m: float = Field(default=6.0, ge=1, description="perimeter fence beyond the outer aisles")

    @model_validator(mode="after")
    def _tiers(self) -> YardConfig:
        p = self.tier_probabilities
        if len(p) < 2 or min(p) < 0 or abs(sum(p) - 1.0) > 1e-6:
            raise ValueError(f"yard.tier_probabilities must be >= 2 non-negative values summing to 1, found {p}")
        return self


class WorldConfig(ServiceConfig):
    """The campus: extent, path network, density of each kind of object; with `yard`, a container
    yard instead (the campus's building, terrain and path keys still apply; trees, walls, parking and
    construction do not)."""

    size_x_m: float = Field(default=250.0, gt=10, description="extent along x (North), metres")
    size_y_m: float = Field(default=250.0, gt=10, description="extent along y, metres")
    outskirts_m: float = Field(default=40.0, ge=0, description="band around the paths' extent still built on")
    terrain_margin_m: float = Field(default=110.0, ge=0, description="terrain beyond the extent: low rays hit ground")
    terrain_res_m: float = Field(default=2.0, gt=0.1, description="terrain mesh grid step")
    terrain_relief_m: float = Field(default=3.0, ge=0, description="typical height of terrain bumps")
    path_spacing_m: float = Field(default=60.0, gt=5, description="mean spacing of the path grid")
    path_removal: float = Field(default=0.15, ge=0, lt=0.6, description="share of grid edges removed")
    path_curviness: float = Field(default=0.12, ge=0, le=0.4, description="lateral bow of curved paths / length")
    held_out_fraction: float = Field(default=0.12, ge=0, le=0.5, description="edges never driven in training")
    building_coverage: float = Field(default=0.2, ge=0, le=0.5, description="target share of ground under buildings")
    building_size_m: tuple[float, float] = (8.0, 40.0)
    building_height_m: tuple[float, float] = (4.0, 24.0)
    path_clearance_m: float = Field(default=5.0, ge=1, description="buildings keep this far from a path's edge")
    tree_row_spacing_m: float = Field(default=10.0, gt=1, description="mean spacing of trees along paths")
    tree_grove_density: float = Field(default=1.5, ge=0, description="extra trees per 1000 m² of open ground")
    conifer_share: float = Field(default=0.2, ge=0, le=1)
    pole_spacing_m: float = Field(default=28.0, gt=2, description="lamp posts along paths")
    wall_probability: float = Field(default=0.35, ge=0, le=1, description="per edge: a wall/fence/hedge beside it")
    parking_lots: int = Field(default=3, ge=0)
    street_parking_probability: float = Field(default=0.2, ge=0, le=1, description="per edge: cars along it")
    construction_sites: int = Field(default=2, ge=0)
    yard: YardConfig | None = Field(default=None, description="a container yard instead of a campus")

    @model_serializer(mode="wrap")
    def _drop_no_yard(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # A campus dumps without the key: its sim_world.json (and config identity) keep their bytes.
        d: dict[str, Any] = handler(self)
        if d.get("yard", 0) is None:
            del d["yard"]
        return d


class LidarConfig(ServiceConfig):
    """The HDL-32E model (elevations and mounting are fixed: NCLT_FORMAT.md)."""

    azimuth_step_deg: float = Field(default=0.5, ge=0.05, le=10, description="real sensor: ~0.16")
    max_range_m: float = Field(default=100.0, gt=1, le=127.0, description="returns beyond are lost")
    min_range_m: float = Field(default=1.0, ge=0, description="returns nearer are dropped")
    range_noise_m: float = Field(default=0.02, ge=0, description="1-sigma range noise")
    dropout: float = Field(default=0.01, ge=0, lt=1, description="random loss of any return")
    intensity_noise: float = Field(default=0.12, ge=0, description="log-normal sigma of intensity")
    foliage_depth_m: float = Field(default=0.35, ge=0, description="mean extra range of returns inside crowns")
    scan_rate_hz: float = Field(default=5.0, gt=0, le=20, description="velodyne_sync rate (NCLT: ~5 Hz)")


class RouteConfig(ServiceConfig):
    """Session length and how the robot drives."""

    scans_per_session: tuple[int, int] = (600, 800)
    cruise_speed_mps: float = Field(default=1.35, gt=0.1, le=5)
    lateral_accel_mps2: float = Field(default=0.35, gt=0)
    accel_mps2: float = Field(default=0.5, gt=0)
    stop_probability: float = Field(default=0.15, ge=0, le=1, description="per path node: a stop")
    stop_duration_s: tuple[float, float] = (1.0, 6.0)
    lateral_offset_m: float = Field(default=0.7, ge=0, description="max offset of a session from path centre")
    new_segments_from: str = Field(default="2012-06-01",
                                   description="test sessions from this date drive held-out edges")
    body_height_m: float = Field(default=0.35, gt=0, description="body origin above ground (sensor ~0.96 m above)")
    start_pause_s: float = Field(default=2.0, ge=0, description="standing still at the start of a session")


class OdometryConfig(ServiceConfig):
    """Wheel odometry + gyro heading: bias and random walk give drift of a few % of distance."""

    speed_scale_sigma: float = Field(default=0.01, ge=0, description="per-session wheel-radius scale error")
    speed_noise: float = Field(default=0.02, ge=0, description="white speed noise as a share of speed")
    yaw_rate_scale_sigma: float = Field(default=0.005, ge=0)
    yaw_rate_bias_sigma: float = Field(default=1.5e-4, ge=0, description="rad/s, per-session initial bias")
    yaw_rate_bias_walk: float = Field(default=3e-6, ge=0, description="rad/s/sqrt(s) bias random walk")
    yaw_rate_noise: float = Field(default=2e-3, ge=0, description="rad/sqrt(s) white noise")
    tilt_noise_deg: float = Field(default=0.15, ge=0, description="IMU roll/pitch error")


class SimConfig(ServiceConfig):
    """Everything `hyloc sim` needs; see `--dump-config`."""

    preset: PresetName = "small"
    seed: int = 0
    out: str | None = Field(default=None, description="NCLT root to write (required to run)")
    sessions: list[str] | None = Field(default=None, description="dates to write; default all 16 of the split")
    batch_scans: int = Field(default=16, ge=1, le=256, description="scans ray-cast together")
    world: WorldConfig = WorldConfig()
    lidar: LidarConfig = LidarConfig()
    route: RouteConfig = RouteConfig()
    odometry: OdometryConfig = OdometryConfig()

    @model_validator(mode="after")
    def _ranges(self) -> SimConfig:
        lo, hi = self.route.scans_per_session
        if not 1 <= lo <= hi:
            raise ValueError(f"route.scans_per_session must be 1 <= min <= max, found {lo, hi}")
        return self


class SimRunConfig(ServiceConfig):
    """How `hyloc sim` reports while it runs (display only: not in sim_world.json, same bytes either way)."""

    progress: bool = Field(default=True, description="a bar on a terminal, a line every 10 s in a log")
    log_level: LogLevel | None = Field(default=None, description="default: info, or $HYLOC_LOG")


#: preset -> overrides of the defaults above.
PRESETS: dict[str, dict[str, Any]] = {
    # Tests: seconds to generate all 16 sessions.
    "tiny": {
        "world": {"size_x_m": 60.0, "size_y_m": 60.0, "outskirts_m": 15.0, "terrain_margin_m": 60.0,
                  "path_spacing_m": 25.0, "building_size_m": (6.0, 14.0), "building_height_m": (3.0, 12.0),
                  "path_clearance_m": 3.0, "tree_row_spacing_m": 8.0, "pole_spacing_m": 15.0,
                  "parking_lots": 1, "street_parking_probability": 0.6, "construction_sites": 1,
                  "terrain_relief_m": 1.0,
                  "held_out_fraction": 0.1},
        "lidar": {"azimuth_step_deg": 1.5},
        "route": {"scans_per_session": (20, 40), "start_pause_s": 0.6},
    },
    # The demo: about 250 x 250 m.
    "small": {},
    # Benchmarks: about 0.5 km², NCLT-sized in area.
    "campus": {
        "world": {"size_x_m": 800.0, "size_y_m": 640.0, "path_spacing_m": 95.0, "building_size_m": (10.0, 60.0),
                  "building_height_m": (4.0, 30.0), "path_clearance_m": 6.0, "parking_lots": 8,
                  "construction_sites": 5, "terrain_relief_m": 4.0},
        "lidar": {"azimuth_step_deg": 0.3},
        "route": {"scans_per_session": (1500, 2500)},
    },
    # Hard for global localisation: ~250 x 250 m of open paving, blocks of identical containers on a
    # regular grid (some moved every session), identical masts, buildings only beyond the fence.
    "yard": {
        "world": {"path_spacing_m": 76.0, "path_removal": 0.0, "path_curviness": 0.0, "terrain_relief_m": 0.4,
                  "building_coverage": 0.08, "building_size_m": (12.0, 45.0), "building_height_m": (5.0, 14.0),
                  "path_clearance_m": 8.0,
                  # Never an empty dict: merging flags over the preset drops empty sections (a campus).
                  "yard": {"row_aisle_spacing_m": 21.0}},
        "route": {"scans_per_session": (600, 800), "cruise_speed_mps": 2.0, "lateral_offset_m": 1.2},
    },
    # Tests: the yard in seconds.
    "yard_tiny": {
        "world": {"size_x_m": 80.0, "size_y_m": 80.0, "outskirts_m": 18.0, "terrain_margin_m": 60.0,
                  "path_spacing_m": 34.0, "path_removal": 0.0, "path_curviness": 0.0, "terrain_relief_m": 0.3,
                  "building_coverage": 0.1, "building_size_m": (6.0, 14.0), "building_height_m": (4.0, 10.0),
                  "path_clearance_m": 6.0, "held_out_fraction": 0.1,
                  "yard": {"row_aisle_spacing_m": 17.0, "mast_height_m": 14.0, "empty_block_share": 0.0}},
        "lidar": {"azimuth_step_deg": 1.5},
        "route": {"scans_per_session": (20, 40), "start_pause_s": 0.6, "cruise_speed_mps": 2.0,
                  "lateral_offset_m": 1.0},
    },
}


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; `over` wins; None values in `over` are ignored (flag not given)."""
    out = dict(base)
    for k, v in over.items():
        if v is None:
            continue
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def preset_data(name: str) -> dict[str, Any]:
    if name not in PRESETS:
        raise ConfigError(f"preset: expected one of {sorted(PRESETS)}, found {name!r}")
    return deep_merge({"preset": name}, PRESETS[name])


def config_for(preset: str = "small", **overrides: Any) -> SimConfig:
    """The preset's config with (nested dict) overrides, validated; for tests and benches."""
    data = deep_merge(preset_data(preset), overrides)
    try:
        return SimConfig.model_validate(data)
    except ValueError as e:
        raise ConfigError(f"invalid sim config: {e}") from e
