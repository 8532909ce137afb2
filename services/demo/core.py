"""Demo plan: which steps run, given which parts of hyloc exist in this installation.

Pure: the runner asks `plan()` what to do and executes it; tests check the plan without running it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pydantic import Field

from common.config import ServiceConfig
from common.errors import HylocError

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
