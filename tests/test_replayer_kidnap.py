"""Kidnapping in replay (DESIGN §6, issue 9): the pure plan in services/replayer/kidnap.py and the NCLT source
playing it. Stamps strictly increasing, the scan period kept across a jump, odometry continuous at the jump
(the step across it is the source's normal step) and exact between later scans, ground truth the true pose of
the scan played, targets deterministic by seed, bad plans refused naming the flag."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from common.config import build_config
from common.errors import ConfigError
from common.geometry import invert_transform
from common.messages import Message, Odometry, PointCloud, PoseStamped
from common.nclt import NcltSession
from services.replayer.config import ReplayConfig, parse_kidnap
from services.replayer.core import ReplayTimingConfig, Scheduled, Timeline
from services.replayer.kidnap import Jump, kidnapped_sequence, plan_jumps, play_sequence, resolve_jump
from services.replayer.nclt_source import NcltSource
from tests.support.handmade_nclt import write_session


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> NcltSession:
    """60 scans at 5 Hz (11.8 s), 1 m/s north with a yaw wobble, odometry with 2 % scale drift."""
    root = write_session(tmp_path_factory.mktemp("kidnap") / "nclt", n_scans=60)
    return NcltSession.open(root, "2012-02-12")


def build(x: Scheduled) -> Message:
    assert x.item.build is not None
    return x.item.build(x.shift_ns, x.pass_index)


def rel(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """T_a⁻¹ · T_b, batched: the motion from a to b in a's frame."""
    return invert_transform(T_a) @ T_b


def test_one_jump_resolves_on_the_scans(session: NcltSession) -> None:
    r = (session.stamps_ns - session.stamps_ns[0]) / 1e9  # 0, 0.2, 0.4, ...
    j = resolve_jump(session.stamps_ns, 2.1, 5.0)
    assert r[j.before] < 2.1 <= r[j.before + 1] and r[j.target - 1] < 5.0 <= r[j.target]
    assert (j.before, j.target) == (10, 25)


def test_played_sequence_stamps_period_odometry_and_ground_truth(session: NcltSession) -> None:
    s = session
    p = kidnapped_sequence(s.stamps_ns, s.T_odom_base, s.T_map_base, at_to_s=[(2.1, 5.0), (7.0, 9.5)])
    assert [(j.before, j.target) for j in p.jumps] == [(10, 25), (34, 48)]
    assert p.scan_index.tolist() == [*range(0, 11), *range(25, 35), *range(48, 60)]
    assert np.all(np.diff(p.stamp_ns) > 0)
    period = np.diff(s.stamps_ns)
    # every output interval is a source interval: the one after the last scan played (normal scan period)
    np.testing.assert_array_equal(np.diff(p.stamp_ns), period[p.scan_index[:-1]])
    assert p.stamp_ns[0] == s.stamps_ns[0]
    # odometry: every step (across a jump too) is the source's step from that scan to the next one
    steps = rel(p.T_odom_base[:-1], p.T_odom_base[1:])
    src_steps = rel(s.T_odom_base[p.scan_index[:-1]], s.T_odom_base[p.scan_index[:-1] + 1])
    np.testing.assert_allclose(steps, src_steps, atol=1e-9)
    # between any two later scans of one segment, exactly the source's relative motion
    seg2 = np.flatnonzero(p.segment == 2)
    a, b = seg2[0], seg2[-1]
    np.testing.assert_allclose(rel(p.T_odom_base[a], p.T_odom_base[b]),
                               rel(s.T_odom_base[p.scan_index[a]], s.T_odom_base[p.scan_index[b]]), atol=1e-9)
    # the jumps are real in the map: ground truth is the true pose of the scan played
    np.testing.assert_array_equal(p.T_map_base, s.T_map_base[p.scan_index])
    m = int(np.flatnonzero(p.segment == 1)[0])
    assert np.linalg.norm(p.T_map_base[m, :3, 3] - p.T_map_base[m - 1, :3, 3]) > 2.5  # ~2.9 m, not 0.2
    # the formula of the brief: T_out after the jump = T_out(replaced scan) · T_src(target)⁻¹ · T_src(t)
    T_out_replaced = p.T_odom_base[m - 1] @ rel(s.T_odom_base[10], s.T_odom_base[11])
    np.testing.assert_allclose(p.T_odom_base[m + 3], T_out_replaced @ rel(s.T_odom_base[25], s.T_odom_base[28]),
                               atol=1e-9)


def test_events_name_the_jump(session: NcltSession) -> None:
    s = session
    p = kidnapped_sequence(s.stamps_ns, s.T_odom_base, s.T_map_base, at_to_s=[(2.1, 5.0)])
    (ev,) = p.events()
    m = int(np.flatnonzero(p.segment == 1)[0])
    r = (s.stamps_ns - s.stamps_ns[0]) / 1e9
    assert ev["type"] == "kidnap" and ev["stamp_ns"] == p.stamp_ns[m]
    assert ev["from_s"] == pytest.approx(r[10]) and ev["to_s"] == pytest.approx(r[25])
    assert ev["from_stamp_ns"] == s.stamps_ns[10] and ev["to_stamp_ns"] == s.stamps_ns[25]
    assert ev["skipped_s"] == pytest.approx(r[25] - r[11])
    assert all(isinstance(v, int | float | str) for v in ev.values())  # ReplayStatus events carry scalars


def test_100hz_odometry_rebased_and_restamped(session: NcltSession) -> None:
    s = session
    p = kidnapped_sequence(s.stamps_ns, s.T_odom_base, s.T_map_base, at_to_s=[(2.1, 5.0)])
    od = s.odometry
    idx, stamps, T = p.odometry(od.stamps_ns, od.T)
    assert np.all(np.diff(stamps) > 0)
    assert np.diff(stamps).max() <= np.diff(od.stamps_ns).max()  # sensor time flows on: no gap at the jump
    seg = np.searchsorted(p.stamp_ns, stamps, side="right") - 1  # the played scan each sample follows
    assert seg.min() >= 0 and stamps[-1] <= p.stamp_ns[-1]
    # consecutive samples move exactly as in the source, except at the jump
    same = np.diff(idx) == 1
    assert np.count_nonzero(~same) == 1
    np.testing.assert_allclose(rel(T[:-1][same], T[1:][same]), rel(od.T[idx[:-1][same]], od.T[idx[1:][same]]),
                               atol=1e-9)
    # continuity at the jump: from the last sample before the target scan to the target scan's odometry,
    # the source's motion from that sample to the scan the jump replaced
    m = int(np.flatnonzero(p.segment == 1)[0])
    last = int(np.flatnonzero(stamps < p.stamp_ns[m])[-1])
    np.testing.assert_allclose(rel(T[last], p.T_odom_base[m]), rel(od.T[idx[last]], s.T_odom_base[11]), atol=1e-9)
    assert stamps[last] == od.stamps_ns[idx[last]]  # before the jump, nothing re-stamped
    # after the jump, the samples are re-stamped by the skipped span and re-based like the scans
    after = stamps > p.stamp_ns[m]
    shift = s.stamps_ns[25] - s.stamps_ns[11]
    np.testing.assert_array_equal(stamps[after], od.stamps_ns[idx[after]] - shift)
    np.testing.assert_allclose(T[after], p.C[1] @ od.T[idx[after]], atol=1e-12)


def test_no_jumps_is_the_session_as_it_is(session: NcltSession) -> None:
    s = session
    p = play_sequence(s.stamps_ns, s.T_odom_base, s.T_map_base)
    np.testing.assert_array_equal(p.stamp_ns, s.stamps_ns)
    np.testing.assert_array_equal(p.T_odom_base, s.T_odom_base)
    idx, stamps, T = p.odometry(s.odometry.stamps_ns, s.odometry.T)
    inside = (s.odometry.stamps_ns >= s.stamps_ns[0]) & (s.odometry.stamps_ns <= s.stamps_ns[-1])
    np.testing.assert_array_equal(idx, np.flatnonzero(inside))
    np.testing.assert_array_equal(stamps, s.odometry.stamps_ns[idx])
    np.testing.assert_array_equal(T, s.odometry.T[idx])


def test_kidnap_every_is_deterministic_by_seed_and_keeps_its_rules(session: NcltSession) -> None:
    st = session.stamps_ns
    r = (st - st[0]) / 1e9

    def draw(seed: int) -> tuple[Jump, ...]:
        return plan_jumps(st, every_s=1.5, min_jump_s=1.0, rng=np.random.default_rng(seed))

    runs = {seed: draw(seed) for seed in range(8)}
    assert draw(3) == runs[3]
    assert len({v for v in runs.values()}) > 1  # the seed matters
    for jumps in runs.values():
        assert jumps
        pos = 0
        for j in jumps:
            assert r[j.before] < r[pos] + 1.5 <= r[j.before + 1]  # every 1.5 s of play since the last target
            assert r[j.target] - r[j.before] >= 1.0 and j.target >= j.before + 2  # at least min_jump skipped
            pos = j.target
    # with an explicit jump: it is kept, and no drawn target skips over it
    for seed in range(8):
        jumps = plan_jumps(st, at_to_s=[(6.0, 8.0)], every_s=1.5, min_jump_s=1.0, rng=np.random.default_rng(seed))
        fixed = resolve_jump(st, 6.0, 8.0)
        assert fixed in jumps
        k = jumps.index(fixed)
        assert all(j.target <= fixed.before for j in jumps[:k])


def test_bad_plans_are_refused_naming_the_flag(session: NcltSession) -> None:
    st = session.stamps_ns
    with pytest.raises(ConfigError, match=r"--kidnap 5:2: the target .* must be after the jump"):
        plan_jumps(st, at_to_s=[(5.0, 2.0)])
    with pytest.raises(ConfigError, match=r"--kidnap 2:30: the target is beyond the session .*11\.8"):
        plan_jumps(st, at_to_s=[(2.0, 30.0)])
    with pytest.raises(ConfigError, match=r"--kidnap: overlapping jumps"):
        plan_jumps(st, at_to_s=[(2.0, 6.0), (5.0, 8.0)])
    with pytest.raises(ConfigError, match=r"--kidnap 2.05:2.1: skips no scan"):
        plan_jumps(st, at_to_s=[(2.05, 2.1)])
    with pytest.raises(ConfigError, match=r"--kidnap"):
        play_sequence(st, session.T_odom_base, session.T_map_base, [Jump(10, 11)])


@pytest.mark.parametrize(("kidnap", "match"), [
    (["5:2"], r"kidnap: .*--kidnap 5:2: the target \(2 s\) must be after the jump"),
    (["2:6", "5:8"], r"kidnap: .*--kidnap 2:6 and 5:8 overlap"),
    (["0:3"], r"kidnap: .*--kidnap 0:3: the jump must be .* after the first scan"),
])
def test_config_refuses_bad_plans(kidnap: list[str], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build_config(ReplayConfig, None, {"data": "d", "session": "s", "kidnap": kidnap})


def test_config_refuses_kidnaps_of_a_recording() -> None:
    with pytest.raises(ConfigError, match=r"--kidnap/--kidnap-every: only replay nclt"):
        build_config(ReplayConfig, None, {"source": "mcap", "file": "r.mcap", "kidnap_every_s": 5.0})


def test_config_dump_reads_back(tmp_path: Path) -> None:
    cfg = build_config(ReplayConfig, None, {"data": "d", "session": "s", "kidnap": ["7:9.5", "2.1:5"],
                                            "kidnap_every_s": 3.0, "kidnap_seed": 4, "kidnap_min_jump_s": 1.0})
    assert cfg.kidnap == [(2.1, 5.0), (7.0, 9.5)]
    f = tmp_path / "c.json"
    f.write_text(cfg.model_dump_json())
    assert build_config(ReplayConfig, f) == cfg
    assert json.loads(f.read_text())["kidnap"] == [[2.1, 5.0], [7.0, 9.5]]
    assert parse_kidnap("20:65") == (20.0, 65.0)
    with pytest.raises(ValueError, match="AT_S:TO_S"):
        parse_kidnap("20-65")


def test_nclt_source_plays_the_plan_with_its_event(session: NcltSession) -> None:
    s = session
    p = kidnapped_sequence(s.stamps_ns, s.T_odom_base, s.T_map_base, at_to_s=[(2.1, 5.0)])
    out = [(x, build(x)) for x in Timeline(NcltSource(s, plan=p),
                                                                         ReplayTimingConfig(rate=None))]
    msgs = [m for _, m in out]
    assert [m.stamp_ns for m in msgs] == sorted(m.stamp_ns for m in msgs)
    scans = [m for m in msgs if isinstance(m, PointCloud)]
    assert [m.stamp_ns for m in scans] == p.stamp_ns.tolist()
    np.testing.assert_array_equal(scans[11].points, s.scan(25).points_base)
    gts = [m for m in msgs if isinstance(m, PoseStamped)]
    np.testing.assert_allclose(gts[11].T_map_base.matrix(), s.T_map_base[25], atol=1e-12)
    scan_odom = [m for m in msgs if isinstance(m, Odometry) and m.covariance is None]
    np.testing.assert_allclose(scan_odom[11].T_odom_base.matrix(), p.T_odom_base[11], atol=1e-12)
    carriers = [(x.item.key, x.item.event) for x, _ in out if x.item.event is not None]
    assert len(carriers) == 3 and all(ev == p.events()[0] for _, ev in carriers)  # odom, ground truth, scan
    assert {k.rsplit("/", 1)[-1] for k, _ in carriers} == {"odom", "ground_truth", "points"}
    # looped, the kidnapped pass stays monotonic with continuous odometry at the wrap
    src = NcltSource(s, plan=p)
    looped = [build(x) for x, _ in zip(
        Timeline(src, ReplayTimingConfig(rate=None, loop=True)), range(2 * len(src.stamps)), strict=False)]
    assert all(a.stamp_ns <= b.stamp_ns for a, b in itertools.pairwise(looped))
    so = [m.T_odom_base.matrix() for m in looped if isinstance(m, Odometry) and m.covariance is None]
    np.testing.assert_allclose(so[len(p.stamp_ns)], so[len(p.stamp_ns) - 1], atol=1e-9)
