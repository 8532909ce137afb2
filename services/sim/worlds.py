"""The world a simulator config describes: the campus (services.sim.world) or the container yard
(services.sim.yard, built from the campus's pieces). One entry point, so neither module imports the other's
dispatch (no import cycle)."""

from __future__ import annotations

from services.sim.config import WorldConfig
from services.sim.world import World, generate_campus
from services.sim.yard import generate_yard


def generate_world(cfg: WorldConfig, seed: int) -> World:
    """The world of `cfg` for `seed`: the yard when cfg.yard is set, else the campus (deterministic)."""
    if cfg.yard is not None:
        return generate_yard(cfg, cfg.yard, seed)
    return generate_campus(cfg, seed)
