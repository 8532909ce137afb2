"""Table II's pieces against slow references: a kidnapped attempt plays the replayer's plan and feeds its filter
what `hyloc replay nclt --kidnap` publishes, one attempt's figures (services.evaluate.attempt.outcome), the
aggregation (per-session rates, times of the successes only, Wilson intervals) and the plan (starts with room,
kidnap jumps far enough, drawn from the seed alone)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar, cast

import numpy as np
import pytest

import services.evaluate.attempt as attempt_module
from common.geometry import euler_to_matrix, invert_transform, make_transform
from common.nclt import NcltSession
from services.evaluate.attempt import (
    HELD_UPDATES,
    SUCCESS_M,
    AttemptRows,
    AttemptRunner,
    AttemptSpec,
    Kidnap,
    Outcome,
    outcome,
    played_scans,
)
from services.evaluate.localisation import (
    PAIRED_KEYS,
    Planned,
    SessionFrames,
    execution_order,
    method_figures,
    paired,
    plan_attempts,
    tasks_of,
    wilson,
)
from services.mcl.config import MclConfig
from services.replayer.kidnap import Jump, kidnapped_sequence, play_sequence
from services.replayer.nclt_source import SCAN, SCAN_ODOM, NcltSource
from tests.support.handmade_nclt import write_session

STATUSES = ("initialising", "converging", "localised", "lost")


def random_odometry(n: int, rng: np.random.Generator) -> np.ndarray:
    T = [np.eye(4)]
    for _ in range(n - 1):
        T.append(T[-1] @ make_transform(euler_to_matrix(0, 0, rng.normal(0, 0.05)), rng.normal([0.3, 0, 0], 0.02)))
    return np.stack(T)


@dataclass
class ArrayFrames:
    """A session's stamps and poses as the attempt's Frames (no points: the plan does not read them)."""

    stamps_ns: np.ndarray
    T_odom_base: np.ndarray
    T_map_base: np.ndarray
    date: str = "2012-01-08"

    def points(self, i: int) -> np.ndarray:
        raise AssertionError("the plan reads no scan")


def update_frames(start: int, n: int, kidnap: Kidnap | None) -> np.ndarray:
    """The obvious reference: the session frame of each of n updates, start, start+1, ... and after a kidnap
    to_frame, to_frame+1, ..."""
    i = np.arange(n, dtype=np.int64)
    if kidnap is None:
        return start + i
    return np.where(i < kidnap.after, start + i, kidnap.to_frame + i - kidnap.after)


def test_a_kidnapped_attempt_plays_the_replayers_plan() -> None:
    rng = np.random.default_rng(0)
    n = 200
    stamps = 1_000_000_000 + np.cumsum(rng.integers(90_000_000, 110_000_000, n)).astype(np.int64)
    odom = random_odometry(n, rng)
    fr = ArrayFrames(stamps, odom, random_odometry(n, rng))
    frames = update_frames(20, 60, Kidnap(after=25, to_frame=130))
    assert frames[:25].tolist() == list(range(20, 45)) and frames[25:].tolist() == list(range(130, 165))
    seq, p = played_scans(fr, 20, 60, 44, 130)
    np.testing.assert_array_equal(seq, frames)
    # the replayer's plan of the whole session (scans 0..44, then 130..): the attempt's 60 scans are its 20..79
    whole = play_sequence(stamps, odom, fr.T_map_base, [Jump(44, 130)])
    np.testing.assert_array_equal(whole.scan_index[20:80], seq)
    np.testing.assert_array_equal(p.stamp_ns, whole.stamp_ns[20:80])
    np.testing.assert_allclose(p.T_odom_base, whole.T_odom_base[20:80], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(p.T_map_base, fr.T_map_base[seq])
    # a backward jump (the evaluation's plan may draw one): the replayer's re-basing all the same, stamps
    # monotonic with the normal period across the jump, odometry moving by the step the robot would have driven
    seq_b, pb = played_scans(fr, 100, 30, 109, 40)
    assert seq_b.tolist() == [*range(100, 110), *range(40, 60)]
    assert np.all(np.diff(pb.stamp_ns) > 0) and pb.stamp_ns[10] - pb.stamp_ns[9] == stamps[110] - stamps[109]
    steps = invert_transform(pb.T_odom_base[:-1]) @ pb.T_odom_base[1:]
    src = seq_b[:-1]
    np.testing.assert_allclose(steps, invert_transform(odom[src]) @ odom[src + 1], atol=1e-9)
    # without a jump the inputs are the session's
    seq0, p0 = played_scans(fr, 5, 30)
    np.testing.assert_array_equal(seq0, update_frames(5, 30, None))
    assert np.array_equal(p0.stamp_ns, stamps[5:35]) and np.array_equal(p0.T_odom_base, odom[5:35])


class FedFilter:
    """Stands in for NdtMcl in an attempt and records what it is fed: (stamp, T_odom_base, points) per update."""

    fed: ClassVar[list[tuple[int, np.ndarray, np.ndarray]]] = []

    def __init__(self, *args: object) -> None:
        FedFilter.fed = []

    def update(self, points_base: np.ndarray, stamp_ns: int, T_odom_base: np.ndarray, prior: object) -> Any:
        FedFilter.fed.append((stamp_ns, T_odom_base.copy(), np.asarray(points_base).copy()))
        return SimpleNamespace(T_map_base=None, status="initialising")


def test_an_attempt_feeds_the_filter_what_the_replayer_plays(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    """One kidnap: the odometry at each scan and the scans, in order, that an attempt feeds its filter are those
    services.replayer.nclt_source plays for `--kidnap AT:TO` at the same frames (built in process, no bus)."""
    session = NcltSession.open(write_session(tmp_path / "nclt", n_scans=60), "2012-02-12")
    frames = SessionFrames(str(tmp_path / "nclt"), "2012-02-12")
    start, after, to, max_updates = 5, 8, 30, 12
    monkeypatch.setattr(attempt_module, "NdtMcl", FedFilter)
    runner = AttemptRunner(cast(Any, None), MclConfig())
    rows = runner.run(AttemptSpec(0, frames.date, start, "uniform", (0,), Kidnap(after, to)), frames, max_updates)
    fed = FedFilter.fed
    assert len(fed) == len(rows.frame) == max_updates  # never a success: the budget, no held check
    assert rows.frame.tolist() == [*range(start, start + after), *range(to, to + max_updates - after)]
    # the same jump as the replayer's flag: AT between the last scan before it and the next, TO at the target
    rel = (session.stamps_ns - session.stamps_ns[0]) / 1e9
    last = start + after - 1
    at_s, to_s = (rel[last] + rel[last + 1]) / 2, (rel[to - 1] + rel[to]) / 2
    plan = kidnapped_sequence(session.stamps_ns, session.T_odom_base, session.T_map_base, at_to_s=[(at_s, to_s)])
    src = NcltSource(session, plan=plan)
    played_odom: list[tuple[int, np.ndarray]] = []
    played_scans: list[tuple[int, np.ndarray]] = []
    for item, kind in zip(src(), src.kinds.tolist(), strict=True):
        if kind in (SCAN_ODOM, SCAN):
            assert item.build is not None
            msg = item.build(0, 0)
            if kind == SCAN_ODOM:
                played_odom.append((msg.stamp_ns, msg.T_odom_base.matrix()))
            else:
                played_scans.append((msg.stamp_ns, np.asarray(msg.points, np.float32)))
    assert len(played_odom) == len(played_scans) == len(plan.scan_index) >= start + len(fed)
    # the attempt starts at frame `start`, which the replay (from the session's first scan) plays at `start`
    for (stamp, T, pts), (o_stamp, o_T), (s_stamp, s_pts) in zip(
            fed, played_odom[start:], played_scans[start:], strict=False):
        assert stamp == o_stamp == s_stamp
        np.testing.assert_allclose(T, o_T, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(pts, s_pts)


def slow_outcome(spec: AttemptSpec, err: list[float], status: list[str], cpu: list[float], max_updates: int
                 ) -> dict[str, object]:
    """The figures, update by update, as the protocol states them."""
    kid = spec.kidnap
    end = min(kid.after if kid else max_updates, max_updates)
    first = next((n for n in range(end) if err[n] < SUCCESS_M), None)
    held = False
    if first is not None:
        stop = min(first + HELD_UPDATES + 1, end if kid else len(err))
        held = all(err[n] < SUCCESS_M for n in range(first, stop))
    decl = next((n for n in range(end) if status[n] == "localised"), None)
    excluded: set[int] = set()
    lost = None
    if kid:
        lost = next((n for n in range(kid.after, max_updates) if status[n] == "lost"), None)
        excluded = set(range(kid.after, lost if lost is not None else max_updates))
    bad = [n for n in range(max_updates) if status[n] == "localised" and not err[n] < SUCCESS_M and n not in excluded]
    track = [err[n] for n in range(first + 1, max_updates) if status[n] == "localised" and n not in excluded] \
        if first is not None else []
    out: dict[str, object] = {
        "success": first is not None, "held": held, "updates_to_success": None if first is None else first + 1,
        "time_s": None if first is None else sum(cpu[: first + 1]), "localised": decl is not None,
        "localised_correct": decl is not None and err[decl] < SUCCESS_M,
        "time_to_localised_s": None if decl is None else sum(cpu[: decl + 1]),
        "false_localised": bool(bad), "false_localised_updates": len(bad),
        "tracking_error_m": float(np.median(track)) if track else None, "cpu_s": sum(cpu)}
    if kid:
        rel = next((n for n in range(kid.after, max_updates) if err[n] < SUCCESS_M), None)
        back = None if lost is None else next(
            (n for n in range(lost, max_updates) if status[n] == "localised" and err[n] < SUCCESS_M), None)
        out.update({"localised_at_kidnap": status[kid.after - 1] == "localised", "detected": lost is not None,
                    "updates_to_detect": None if lost is None else lost - kid.after + 1,
                    "updates_to_relocalise": None if rel is None else rel - kid.after + 1,
                    "updates_to_relocalised_declared": None if back is None else back - kid.after + 1})
    return out


@pytest.mark.parametrize("case", range(60))
def test_attempt_figures_equal_a_slow_reference(case: int) -> None:
    rng = np.random.default_rng(case)
    max_updates = int(rng.integers(15, 40))
    kid = Kidnap(int(rng.integers(3, max_updates - 3)), 500) if case % 3 == 0 else None
    n = max_updates + (int(rng.integers(0, HELD_UPDATES + 1)) if kid is None else 0)
    # runs of converging then low errors, so successes, held runs and wrong declarations all occur
    err = np.where(rng.random(n) < 0.6, rng.exponential(0.4, n), rng.exponential(5.0, n))
    err[: int(rng.integers(0, 5))] = np.inf  # initialising: no estimate
    status = [STATUSES[int(i)] for i in rng.choice(4, n, p=[0.05, 0.35, 0.45, 0.15])]
    cpu = rng.exponential(0.05, n)
    spec = AttemptSpec(case, "2012-02-12", 40, "fixed", (0, case), kid)
    o = outcome(AttemptRows(spec, err, tuple(status), cpu, np.arange(n), max_updates))
    want = slow_outcome(spec, err.tolist(), status, cpu.tolist(), max_updates)
    for k, v in want.items():
        got = getattr(o, k)
        if isinstance(v, float):
            assert got == pytest.approx(v, rel=1e-12), k
        else:
            assert got == v, k
    assert o.kidnapped == (kid is not None) and o.updates == n


def fake_outcome(rng: np.random.Generator, i: int, method: str, session: str, kidnapped: bool = False) -> Outcome:
    ok = bool(rng.random() < 0.7)
    loc = bool(rng.random() < 0.6)
    kw = {}
    if kidnapped:
        det = bool(rng.random() < 0.8)
        kw = {"kidnapped": True, "localised_at_kidnap": bool(rng.random() < 0.9), "detected": det,
              "updates_to_detect": int(rng.integers(1, 6)) if det else None,
              "updates_to_relocalise": int(rng.integers(1, 30)) if rng.random() < 0.7 else None,
              "updates_to_relocalised_declared": int(rng.integers(3, 40)) if rng.random() < 0.6 else None}
    return Outcome(index=i, session=session, method=method, start=10, updates=140, cpu_s=float(rng.uniform(1, 9)),
                   success=ok, held=ok and bool(rng.random() < 0.8),
                   updates_to_success=int(rng.integers(1, 140)) if ok else None,
                   time_s=float(rng.exponential(0.5)) if ok else None, localised=loc,
                   localised_correct=loc and bool(rng.random() < 0.9),
                   updates_to_localised=int(rng.integers(3, 140)) if loc else None,
                   time_to_localised_s=float(rng.exponential(1.0)) if loc else None,
                   false_localised=bool(rng.random() < 0.1), false_localised_updates=0,
                   tracking_error_m=float(rng.exponential(0.1)) if ok else None, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("any_success", [True, False], ids=["some", "none"])
def test_table2_figures_are_written_without_warnings(tmp_path: Path, any_success: bool) -> None:
    """With successes the figures carry a legend; with none (a partial table) they say so on their face, not
    through matplotlib's empty-legend warning."""
    from services.evaluate.plots import time_cdf_png, time_per_session_png

    rng = np.random.default_rng(5)
    dates = ["2012-02-12", "2012-04-29"]
    outs = [fake_outcome(rng, i, m, dates[i % 2]) for m in ("gp", "sc") for i in range(8)]
    if not any_success:
        outs = [replace(o, success=False, held=False, updates_to_success=None, time_s=None) for o in outs]
    assert any(o.success for o in outs) == any_success
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. matplotlib's "No artists with labels found to put in legend"
        paths = [time_per_session_png(outs, ["gp", "sc"], dates, tmp_path / "per_session.png", "t"),
                 time_cdf_png(outs, ["gp", "sc"], tmp_path / "cdf.png", "t", success_m=0.75)]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_aggregation_equals_a_slow_reference() -> None:
    rng = np.random.default_rng(3)
    dates = ["2012-02-12", "2012-04-29", "2012-05-11"]
    outs = [fake_outcome(rng, i, "gp", dates[int(rng.integers(0, 3))]) for i in range(300)]
    outs += [fake_outcome(rng, 300 + i, "gp", dates[0], kidnapped=True) for i in range(40)]
    f = method_figures(outs, dates)
    main = [o for o in outs if not o.kidnapped]
    assert f["attempts"] == 300
    assert f["success_rate"] == pytest.approx(sum(1 for o in main if o.success) / 300)
    assert f["held_success_rate"] == pytest.approx(sum(1 for o in main if o.held) / 300)
    # times: of the successes only (a failure has no time: it is censored, not zero, not 140 updates' worth)
    t = [float(o.time_s) for o in main if o.success and o.time_s is not None]
    assert len(t) == sum(o.success for o in main)
    mean = sum(t) / len(t)
    assert f["mean_time_s"] == pytest.approx(mean)
    assert f["std_time_s"] == pytest.approx(math.sqrt(sum((x - mean) ** 2 for x in t) / (len(t) - 1)))
    assert f["median_time_s"] == pytest.approx(float(np.median(t)))
    for d in dates:
        rows = [o for o in main if o.session == d]
        ps = f["per_session"][d]
        assert ps["attempts"] == len(rows)
        assert ps["success_rate"] == pytest.approx(sum(o.success for o in rows) / len(rows))
        assert ps["held_success_rate"] == pytest.approx(sum(o.held for o in rows) / len(rows))
    assert sum(p["attempts"] for p in f["per_session"].values()) == 300
    loc = [o for o in main if o.localised]
    assert f["localised_within_share"] == pytest.approx(len(loc) / 300)
    assert f["median_time_to_localised_s"] == pytest.approx(float(np.median([o.time_to_localised_s for o in loc])))
    assert f["false_localised_rate"] == pytest.approx(sum(o.false_localised for o in main) / 300)
    lo, hi = f["success_rate_ci95"]
    assert lo < f["success_rate"] < hi
    k = f["kidnap"]
    kid = [o for o in outs if o.kidnapped]
    before = [o for o in kid if o.localised_at_kidnap]
    assert k["attempts"] == 40 and k["localised_at_kidnap"] == len(before)
    assert k["detected_share"] == pytest.approx(sum(bool(o.detected) for o in before) / len(before))
    assert k["median_updates_to_detect"] == pytest.approx(
        float(np.median([o.updates_to_detect for o in before if o.detected])))


def test_paired_compares_every_method_on_a_subset_methods_own_attempts() -> None:
    """With sc on its first 30 and uniform on its first 10 of 100 attempts, `paired` holds, for N = 10 and 30,
    each method that ran all N, figured over exactly attempts 0..N-1 (a slow count as the reference)."""
    rng = np.random.default_rng(8)
    limits = {"sc": 30, "uniform": 10}
    outs = [fake_outcome(rng, i, m, "2012-02-12") for m in ("gp", "fixed", "sc", "uniform") for i in range(100)
            if i < limits.get(m, 100)]
    outs += [fake_outcome(rng, 100 + i, m, "2012-02-12", kidnapped=True) for m in ("gp", "sc") for i in range(5)]
    doc = paired(outs, ["gp", "fixed", "sc", "uniform"], limits)
    assert list(doc) == ["10", "30"]
    assert list(doc["10"]) == ["gp", "fixed", "sc", "uniform"] and list(doc["30"]) == ["gp", "fixed", "sc"]
    for n, rows in doc.items():
        for m, f in rows.items():
            mine = [o for o in outs if o.method == m and not o.kidnapped and o.index < int(n)]
            assert f["attempts"] == int(n) == len(mine)
            assert f["success_rate"] == pytest.approx(sum(o.success for o in mine) / len(mine))
            assert f["held_success_rate"] == pytest.approx(sum(o.held for o in mine) / len(mine))
            t = [float(o.time_s) for o in mine if o.success and o.time_s is not None]
            assert f["median_time_s"] == pytest.approx(float(np.median(t)))
            assert set(f) == set(PAIRED_KEYS)


def test_method_attempts_limit_the_attempts_and_the_kidnaps_by_the_same_share() -> None:
    plan = [Planned(i, "2012-02-12", 20 + i) for i in range(8)]
    plan += [Planned(8 + i, "2012-02-12", 30, Kidnap(3, 90)) for i in range(4)]
    tasks = tasks_of(plan, ["gp", "sc", "fixed", "uniform"], {"sc": 3, "fixed": 4, "uniform": 2}, seed=1)
    runs = {m: [t.index for t in tasks if t.method == m] for m in ("gp", "sc", "fixed", "uniform")}
    # sc: 3 of 8 attempts, ceil(3 * 4 / 8) = 2 of 4 kidnaps; fixed: 4 of 8, 2 of 4; uniform never kidnapped
    assert runs == {"gp": list(range(12)), "sc": [0, 1, 2, 8, 9], "fixed": [0, 1, 2, 3, 8, 9], "uniform": [0, 1]}


def test_every_prefix_of_the_run_holds_each_methods_share() -> None:
    specs = [AttemptSpec(i, "2012-02-12", 20, m, (0, i)) for m, n in (("gp", 1100), ("sc", 220), ("uniform", 50))
             for i in range(n)]
    order = execution_order(specs)
    assert sorted(order) == list(range(len(specs)))
    for m in ("gp", "sc", "uniform"):
        mine = [k for k in order if specs[k].method == m]
        assert mine == sorted(mine)  # each method in its own order
    for cut in range(1, len(order) + 1, 37):
        share = cut / len(order)
        for m, n in (("gp", 1100), ("sc", 220), ("uniform", 50)):
            got = sum(specs[k].method == m for k in order[:cut])
            assert abs(got - share * n) <= 1, (cut, m, got, share * n)


def test_method_attempts_config_is_checked() -> None:
    from pydantic import ValidationError

    from services.evaluate.config import LocalisationEvalConfig
    cfg = LocalisationEvalConfig.model_validate({"attempts": 100, "method_attempts": {"sc": 30, "gp_multi": 200},
                                                 "uniform_attempts": 10})
    assert cfg.attempt_limits() == {"sc": 30, "uniform": 10}  # 200 of 100 is no limit
    for bad in ({"sc": 0}, {"uniform": 5}, {"scancontext": 3}):
        with pytest.raises(ValidationError):
            LocalisationEvalConfig.model_validate({"attempts": 100, "method_attempts": bad, "uniform_attempts": 10})


def test_wilson_interval_known_values() -> None:
    z = 1.959963984540054
    assert wilson(0, 10) == pytest.approx([0.0, z * z / (10 + z * z)])  # the closed form at k = 0
    lo, hi = wilson(93, 100)  # type: ignore[misc]
    assert lo == pytest.approx(0.8626, abs=1e-4) and hi == pytest.approx(0.9657, abs=1e-4)
    assert wilson(5, 0) is None


def test_the_plan_has_room_and_depends_on_the_seed_only() -> None:
    lengths = {"2012-02-12": 400, "2012-04-29": 1200, "2012-05-11": 100}  # the last has no room
    rng = np.random.default_rng(0)
    positions = {d: np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0) * [1, 1, 0] for d, n in lengths.items()}
    before, after = 9, 150
    plan = plan_attempts(lengths, positions, 2000, 50, before, after, 70, 5.0, seed=7)
    assert plan == plan_attempts(lengths, positions, 2000, 50, before, after, 70, 5.0, seed=7)
    assert plan != plan_attempts(lengths, positions, 2000, 50, before, after, 70, 5.0, seed=8)
    assert [p.index for p in plan] == list(range(2050))
    for p in plan:
        assert before <= p.start <= lengths[p.session] - after
    normal = plan[:2000]
    assert all(p.kidnap is None for p in normal) and all(p.kidnap is not None for p in plan[2000:])
    # uniform over frames: sessions in proportion to their room (242 and 1042 start frames)
    share = sum(p.session == "2012-04-29" for p in normal) / 2000
    assert share == pytest.approx(1042 / 1284, abs=0.03)
    for p in plan[2000:]:
        assert p.kidnap is not None and p.kidnap.after == 70
        g, left = p.kidnap.to_frame, p.start + 69
        assert g >= 0 and g + after - 70 <= lengths[p.session]
        assert np.linalg.norm(positions[p.session][g] - positions[p.session][left]) >= 5.0
    tasks = tasks_of(plan, ["gp", "uniform"], {"uniform": 10}, seed=7)
    assert sum(t.method == "uniform" for t in tasks) == 10 and sum(t.method == "gp" for t in tasks) == 2050
    assert all(t.seed == (7, t.index) for t in tasks)


def test_a_filter_seed_draws_the_same_attempts_particles_again() -> None:
    from services.evaluate.config import LocalisationEvalConfig

    base = LocalisationEvalConfig(seed=7)
    again = LocalisationEvalConfig(seed=7, filter_seed=3)
    assert base.filters_seed == 7 and again.filters_seed == 3
    lengths = {"2012-02-12": 400}
    positions = {"2012-02-12": np.cumsum(np.full((400, 3), 0.3), axis=0)}
    plan = plan_attempts(lengths, positions, 20, 2, 9, 150, 70, 5.0, seed=base.seed)  # the plan: base seed alone
    first, second = tasks_of(plan, ["gp"], {}, base.filters_seed), tasks_of(plan, ["gp"], {}, again.filters_seed)
    assert [(t.index, t.session, t.start, t.kidnap) for t in first] == [(t.index, t.session, t.start, t.kidnap)
                                                                        for t in second]
    assert all(a.seed == (7, a.index) and b.seed == (3, b.index) for a, b in zip(first, second, strict=True))


def test_sc_without_bench_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib

    from common.errors import ConfigError
    from services.evaluate.config import LocalisationEvalConfig
    from services.evaluate.localisation import scan_context_database

    real = importlib.import_module

    def no_bench(name: str, package: str | None = None) -> object:
        if name.startswith("bench"):
            raise ModuleNotFoundError(f"No module named {name!r}")
        return real(name, package)

    monkeypatch.setattr(importlib, "import_module", no_bench)
    with pytest.raises(ConfigError, match=r"method sc needs bench/scancontext.py .*drop sc from --methods"):
        cfg = LocalisationEvalConfig.model_validate({"data": "/nowhere", "methods": ["sc"]})
        scan_context_database(cfg, ["2012-01-08"])
