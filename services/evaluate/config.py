"""Configuration of `hyloc evaluate`: every flag, so --dump-config shows it and the results record it."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from common.config import ServiceConfig
from services.gp.multimodal import MultimodalConfig
from services.mcl.config import MclConfig

Method = Literal["gp", "fixed", "uniform", "sc", "gp_multi", "fixed_multi"]
DEFAULT_METHODS: tuple[Method, ...] = ("gp", "fixed", "uniform")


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
    components: MultimodalConfig = Field(default_factory=MultimodalConfig,
                                         description="the multimodal System 1's components (recall@1 and recall@K, "
                                                     "reported when the model has a place bank)")
    turned_choice: bool = Field(False, description="System 1 as `gp serve --turned-choice` serves it: each BEV "
                                "turned 180° predicted too, the GP's more certain answer kept")
    progress: bool = Field(True, description="show progress")


class LocalisationEvalConfig(ServiceConfig):
    """`hyloc evaluate localisation`: the paper's Table II protocol (DESIGN §7 evaluate) on the test sessions."""

    data: str | None = Field(None, description="NCLT root (real or simulated)")
    split: str | None = Field(None, description="split file (null: the shipped paper split)")
    map: str | None = Field(None, description="NDT map of the same world (hyloc map build)")
    model: str | None = Field(None, description="trained System 1 model (hyloc gp train); gp and fixed seed from it")
    out: str | None = Field(None, description="output folder: table2.json, table2.md, attempts.jsonl, PNGs")
    methods: list[Method] = Field(
        default_factory=lambda: list(DEFAULT_METHODS), min_length=1,
        description="gp, fixed (System 1's mean, fixed covariance), uniform (the paper's baseline), sc (the "
                    "filter in fixed mode seeded by Scan Context, bench/scancontext.py), gp_multi and fixed_multi "
                    "(gp and fixed with System 1's multimodal seeds: the model needs a place bank)")
    attempts: int = Field(100, ge=1, description="attempts, the same starts for every method")
    uniform_attempts: int | None = Field(None, ge=1,
                                         description="uniform runs only the first N attempts (null: all of them)")
    method_attempts: dict[Method, int] = Field(
        default_factory=dict,
        description="methods that run only the first N attempts, e.g. {\"sc\": 300}, and the same share of the "
                    "kidnap attempts; table2 then also compares every method on the first N (`paired`)")
    max_updates: int = Field(140, ge=1, description="updates per attempt: success within these (the paper's 140)")
    kidnaps: int = Field(0, ge=0, description="extra attempts with a kidnap (every method but uniform)")
    kidnap_after: int = Field(70, ge=1, description="updates before the kidnap's jump")
    kidnap_min_jump_m: float = Field(20.0, ge=0, description="the jump lands at least this far from where it left")
    workers: int = Field(1, ge=1, description="worker processes (spawned; results do not depend on the count)")
    seed: int = Field(0, description="base seed: start frames, kidnaps and (unless filter_seed) each attempt's "
                                     "filter generator")
    filter_seed: int | None = Field(
        None, description="the filters' generators from (this, attempt index) instead of the base seed: the same "
                          "attempts with other particle draws, to see how much a figure owes to the draw "
                          "(null: the base seed)")
    filter: MclConfig = Field(default_factory=MclConfig, description="the filter (init is set per method)")
    sc: dict[str, Any] = Field(default_factory=dict,
                               description="ScanContextConfig overrides for method sc (bench/scancontext.py)")
    components: MultimodalConfig = Field(default_factory=MultimodalConfig,
                                         description="System 1's multimodal seeds (methods gp_multi, fixed_multi)")
    turned_choice: bool = Field(False, description="System 1's seeds as `gp serve --turned-choice` serves them: the "
                                "BEV turned 180° predicted too, the GP's more certain answer kept (every method that "
                                "seeds from System 1)")
    progress: bool = Field(True, description="show progress")
    budget_minutes: float | None = Field(None, gt=0,
                                         description="start no attempt after this many minutes of wall clock: the "
                                                     "tables then cover the runs that finished (marked partial, "
                                                     "each method's share alike) and --resume runs the rest")
    resume: bool = Field(False, description="continue an interrupted run from OUT/attempts.partial.jsonl (the "
                         "same config, map and model; else refused)")

    @model_validator(mode="after")
    def _one_uniform_limit(self) -> LocalisationEvalConfig:
        for m, n in self.method_attempts.items():
            if n < 1:
                raise ValueError(f"method_attempts.{m}: expected at least 1 attempt, found {n}")
        u = self.method_attempts.get("uniform")
        if u is not None and self.uniform_attempts is not None and u != self.uniform_attempts:
            raise ValueError(f"uniform_attempts {self.uniform_attempts} and method_attempts.uniform {u} disagree")
        return self

    @property
    def filters_seed(self) -> int:
        """The seed of the attempts' filter generators (filter_seed, else the base seed)."""
        return self.seed if self.filter_seed is None else self.filter_seed

    def run_limits(self) -> dict[str, int]:
        """attempt_limits of the methods this run runs."""
        return {m: n for m, n in self.attempt_limits().items() if m in self.methods}

    def attempt_limits(self) -> dict[str, int]:
        """Method -> how many of the first normal attempts it runs (methods absent run all of them)."""
        limits: dict[str, int] = {m: n for m, n in self.method_attempts.items() if n < self.attempts}
        if self.uniform_attempts is not None and self.uniform_attempts < self.attempts:
            limits["uniform"] = self.uniform_attempts
        return limits
