"""Demo plan: which steps run, given which parts of hyloc exist in this installation.

Pure: the runner asks `plan()` what to do and executes it; tests check the plan without running it.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import Field

from common.config import ServiceConfig

#: the parts of the full pipeline, in data-flow order, with the command that provides each
PIPELINE = (
    ("sim", "simulated NCLT sessions (hyloc sim)"),
    ("record", "MCAP recorder (hyloc record)"),
    ("replay", "NCLT replayer (hyloc replay nclt)"),
    ("map", "NDT map of the training sessions (hyloc map build)"),
    ("mcl", "System 2: NDT-MCL filter (hyloc mcl)"),
    ("bev", "bird's-eye-view accumulator (hyloc bev)"),
    ("gp", "System 1: deep-kernel GP (hyloc gp serve)"),
    ("evaluate", "the paper's evaluation (hyloc evaluate)"),
)


class DemoConfig(ServiceConfig):
    out: str = Field("out/demo", description="working folder: data, map, recording, pictures")
    preset: str = Field("small", description="simulator preset for the built-in world")
    seed: int = 0
    session: str = Field("2012-02-12", description="test session to replay")
    duration_s: float = Field(60.0, gt=0, description="seconds of the session to replay")
    rate: float | None = Field(None, description="replay rate; null = as fast as possible")


@dataclass(frozen=True)
class DemoPlan:
    steps: tuple[str, ...]
    missing: tuple[str, ...]  # descriptions of pipeline parts not built yet


def plan(available: set[str]) -> DemoPlan:
    """The steps to run with the commands in `available`, and the parts still missing."""
    steps = [name for name, _ in PIPELINE if name in available]
    missing = [desc for name, desc in PIPELINE if name not in available]
    return DemoPlan(tuple(steps), tuple(missing))
