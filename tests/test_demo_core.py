"""The demo's plan and its localisation report (pure parts of services.demo)."""

from __future__ import annotations

import math

import numpy as np

from common.geometry import Pose
from common.messages import PoseEstimate, PoseStamped
from services.demo.core import PIPELINE, localisation_report, plan


def test_plan_lists_missing_parts_in_pipeline_order() -> None:
    p = plan({"sim", "record", "replay"})
    assert p.steps == ("sim", "record", "replay")
    assert len(p.missing) == len(PIPELINE) - 3 and "System 2" in p.missing[1]
    assert plan({name for name, _ in PIPELINE}).missing == ()


def _est(t: int, x: float | None, status: str) -> PoseEstimate:
    pose = None if x is None else Pose(np.array([x, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    return PoseEstimate(stamp_ns=t, source_stamp_ns=t, T_map_base=pose,
                        covariance=None if x is None else np.eye(6), status=status, n_particles=10,
                        n_eff=5.0, update_ms=1.0)


def test_localisation_report_pairs_by_stamp_and_finds_success() -> None:
    gts = [PoseStamped(stamp_ns=t, T_map_base=Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])))
           for t in (1, 2, 3, 4)]
    ests = [_est(4, 0.1, "localised"), _est(1, None, "initialising"), _est(2, 5.0, "converging"),
            _est(3, 0.5, "converging"), _est(9, 0.0, "localised")]  # stamp 9 has no ground truth
    rep = localisation_report(ests, gts)
    assert rep.stamps_ns == (1, 2, 3, 4)
    assert math.isnan(rep.error_m[0]) and rep.error_m[1:] == (5.0, 0.5, 0.1)
    assert rep.first_success == 2 and rep.first_localised == 3
    assert "within 0.75 m after 3 updates" in rep.summary() and "max 0.10 m" in rep.summary()


def test_kidnap_outcomes_count_updates_to_detect_and_to_relocalise() -> None:
    from services.demo.core import LocalisationReport, kidnap_outcomes

    status = ["localised"] * 5 + ["localised", "converging", "lost", "converging", "converging", "localised",
                                  "localised"] + ["localised", "localised", "localised"]
    err = [0.1] * 5 + [30.0, 30.0, 30.0, 5.0, 0.5, 2.0, 0.3] + [0.2, 9.0, 9.0]
    stamps = tuple(range(100, 100 + len(status)))
    rep = LocalisationReport(stamps, tuple(err), tuple([0.0] * len(err)), tuple(status), 0, 0)
    first, second = kidnap_outcomes(rep, [105, 112])
    assert (first.stamp_ns, first.updates_to_detect, first.updates_to_relocalise) == (105, 3, 7)
    assert first.detected and first.recovered
    # the second kidnap: never `lost` (wrongly still `localised` 9 m off): not detected, not recovered
    assert second.updates_to_detect is None and not second.recovered


def test_kidnap_plan_spreads_the_jumps_over_the_replay() -> None:
    import pytest

    from services.demo.core import DemoError, kidnap_plan

    assert kidnap_plan(0, 60, 140) == []
    assert kidnap_plan(2, 60, 140) == ["20.000:60.000", "80.000:120.000"]  # skip (140 - 60) / 2 = 40 s
    assert kidnap_plan(1, 30, 300) == ["15.000:75.000"]  # skip capped at 60 s
    with pytest.raises(DemoError, match="too short"):
        kidnap_plan(3, 60, 80)
