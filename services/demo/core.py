"""Demo plan: which steps run, given which parts of hyloc exist in this installation.

Pure: the runner asks `plan()` what to do and executes it; tests check the plan without running it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from pydantic import Field

from common.config import ServiceConfig
from common.errors import HylocError

#: the parts of the full pipeline, in data-flow order, with the command that provides each
PIPELINE = (
    ("sim", "simulated NCLT sessions (hyloc sim)"),
    ("record", "MCAP recorder (hyloc record)"),
    ("replay", "NCLT replayer with kidnaps (hyloc replay nclt)"),
    ("map", "NDT map of the training sessions (hyloc map build)"),
    ("mcl", "System 2: NDT-MCL filter (hyloc mcl)"),
    ("bev", "bird's-eye-view accumulator (hyloc bev)"),
    ("gp", "System 1: deep-kernel GP (hyloc gp train, hyloc gp serve)"),
)


class DemoConfig(ServiceConfig):
    out: str = Field(default="out/demo", description="working folder: data, map, model, recording, pictures")
    preset: str = Field(default="small", description="simulator preset for the built-in world")
    seed: int = Field(default=0, description="the simulator's seed")
    session: str = Field(default="2012-02-12", description="test session to replay")
    duration_s: float = Field(default=60.0, gt=0, description="seconds of the session to replay")
    kidnaps: int = Field(default=2, ge=0, description="kidnaps during the replay (evenly spaced)")
    kidnap_at: list[str] = Field(
        default_factory=list, description="explicit kidnaps 'AT:TO' (s of the session) instead of `kidnaps` drawn")
    sim_config: str | None = Field(default=None, description="--config FILE for `hyloc sim` (e.g. longer sessions)")
    model: str | None = Field(
        default=None, description="System 1 model (hyloc gp train); null: OUT/<world>_gp.pt, else the one shipped "
                                  "in models/ for this world, else trained now")
    train_config: str | None = Field(default=None, description="--config FILE for `hyloc gp train` when training")
    system1: Literal["gp", "ground_truth"] = Field(
        default="gp", description="where seeds come from: `gp` (bev + gp serve, the real System 1) or `ground_truth` "
                                  "(a test tool: ground truth + 10 m noise, mcl in fixed mode; no bev, no gp)")


class DemoError(HylocError):
    """A step of the demo failed: a service that did not start or exited non-zero (one line, naming it)."""


def last_line(text: str) -> str:
    """The last non-blank line of a log (what a one-line error quotes), or "(no output)"."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


@dataclass(frozen=True)
class DemoPlan:
    steps: tuple[str, ...]
    missing: tuple[str, ...]  # descriptions of pipeline parts not built yet


def plan(available: set[str]) -> DemoPlan:
    """The steps to run with the commands in `available`, and the parts still missing."""
    steps = [name for name, _ in PIPELINE if name in available]
    missing = [desc for name, desc in PIPELINE if name not in available]
    return DemoPlan(tuple(steps), tuple(missing))


@dataclass(frozen=True)
class LocalisationReport:
    """System 2's estimates against ground truth, scan by scan (stamps in ns, errors in m and deg)."""

    stamps_ns: tuple[int, ...]
    error_m: tuple[float, ...]  # NaN where the filter had no estimate yet
    error_deg: tuple[float, ...]
    status: tuple[str, ...]
    first_success: int | None  # index of the first estimate within 0.75 m (the paper's success)
    first_localised: int | None  # index of the first `localised` status

    def figures(self) -> dict[str, Any]:
        """The report as JSON-ready figures (what `localisation.json` holds; tests read it)."""
        import numpy as np

        after = np.array(self.error_m[self.first_localised:]) if self.first_localised is not None else np.zeros(0)
        deg = np.array(self.error_deg[self.first_localised:]) if self.first_localised is not None else np.zeros(0)
        finite = after[np.isfinite(after)]
        return {
            "scans": len(self.stamps_ns),
            "first_success_update": None if self.first_success is None else self.first_success + 1,
            "first_localised_update": None if self.first_localised is None else self.first_localised + 1,
            "statuses": {s: self.status.count(s) for s in sorted(set(self.status))},
            "median_error_after_localised_m": float(np.median(finite)) if len(finite) else None,
            "max_error_after_localised_m": float(np.max(finite)) if len(finite) else None,
            "median_rot_error_after_localised_deg": float(np.nanmedian(deg)) if len(finite) else None,
        }

    def summary(self) -> str:
        import numpy as np

        n = len(self.stamps_ns)
        if n == 0:
            return "no estimates"
        parts = [f"{n} scans"]
        if self.first_success is None:
            parts.append("never within 0.75 m")
        else:
            dt = (self.stamps_ns[self.first_success] - self.stamps_ns[0]) / 1e9
            parts.append(f"within 0.75 m after {self.first_success + 1} updates ({dt:.1f} s of sensor time)")
        if self.first_localised is not None:
            after = np.array(self.error_m[self.first_localised:])
            deg = np.array(self.error_deg[self.first_localised:])
            parts.append(f"'localised' from update {self.first_localised + 1}, from then on median error "
                         f"{np.nanmedian(after):.3f} m / {np.nanmedian(deg):.2f} deg, max {np.nanmax(after):.2f} m")
        return "; ".join(parts)


def localisation_report(estimates: list, ground_truth: list, success_m: float = 0.75) -> LocalisationReport:
    """Pair `PoseEstimate`s with the `PoseStamped` ground truth of the same scan stamp."""
    import numpy as np

    from common.geometry import rotation_angle

    gt = {g.stamp_ns: g.T_map_base.matrix() for g in ground_truth}
    stamps, err, deg, status = [], [], [], []
    for e in sorted(estimates, key=lambda m: m.source_stamp_ns):
        T_gt = gt.get(e.source_stamp_ns)
        if T_gt is None:
            continue
        stamps.append(e.source_stamp_ns)
        status.append(e.status)
        if e.T_map_base is None:
            err.append(float("nan"))
            deg.append(float("nan"))
            continue
        T = e.T_map_base.matrix()
        err.append(float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3])))
        deg.append(float(np.degrees(rotation_angle(T[:3, :3], T_gt[:3, :3]))))
    first_success = next((i for i, x in enumerate(err) if x < success_m), None)
    first_localised = next((i for i, s in enumerate(status) if s == "localised"), None)
    return LocalisationReport(tuple(stamps), tuple(err), tuple(deg), tuple(status), first_success, first_localised)


@dataclass(frozen=True)
class KidnapOutcome:
    """What the filter did after one kidnap (the scans jumped elsewhere, odometry stayed continuous):
    updates_to_detect counts scans from the first one after the jump to the first `lost` (None: never
    detected); updates_to_relocalise from the jump to the first `localised` estimate within success_m of the
    truth after the detection (None: not within the replay)."""

    stamp_ns: int
    updates_to_detect: int | None
    updates_to_relocalise: int | None

    @property
    def detected(self) -> bool:
        return self.updates_to_detect is not None

    @property
    def recovered(self) -> bool:
        return self.updates_to_relocalise is not None


def kidnap_outcomes(report: LocalisationReport, kidnap_stamps_ns: list[int], success_m: float = 0.75
                    ) -> list[KidnapOutcome]:
    """Pair each kidnap (the output stamp of the first scan after the jump, from replay/status) with the
    estimates that follow it, up to the next kidnap."""
    stamps = list(report.stamps_ns)
    out = []
    bounds = sorted(kidnap_stamps_ns) + [2**63 - 1]
    for k, t in enumerate(bounds[:-1]):
        idx = [i for i, s in enumerate(stamps) if t <= s < bounds[k + 1]]
        detect = next((n for n, i in enumerate(idx) if report.status[i] == "lost"), None)
        back = None
        if detect is not None:
            back = next((n for n, i in enumerate(idx) if n > detect and report.status[i] == "localised"
                         and report.error_m[i] < success_m), None)
        out.append(KidnapOutcome(int(t), None if detect is None else detect + 1, None if back is None else back + 1))
    return out


def kidnap_plan(n: int, duration_s: float, session_s: float) -> list[str]:
    """n kidnaps spread over a replay of duration_s (played time) of a session session_s long, as `--kidnap
    AT:TO` pairs in session seconds: after each stretch of duration_s / (n + 1) the scans jump ahead by the
    same skip, as long as the session allows (at most 60 s, at least 10 s), so every kidnap happens within the
    replay and has time after it to re-localise."""
    if n <= 0:
        return []
    stretch = duration_s / (n + 1)
    skip = min(60.0, (session_s - duration_s) / n)
    if skip < 10.0:
        raise DemoError(f"the session is {session_s:.0f} s long: too short for {n} kidnaps in a {duration_s:.0f} s "
                        "replay (each needs 10 s to skip); use --duration or --kidnaps")
    plan, t = [], 0.0
    for _ in range(n):
        t += stretch
        plan.append(f"{t:.3f}:{t + skip:.3f}")
        t += skip
    return plan
