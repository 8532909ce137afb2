"""The NDT-MCL filter core (services.mcl.core) end to end on a `tiny` simulated dataset.

The map is built by `hyloc map build` from four training sessions; the filter runs on the two test
sessions (a winter one like the training, and 2012-04-29 with foliage the map has not seen). Seeds are
made from ground truth (System 1 does not exist here): that is what the `gp` and `fixed` modes take.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, invert_transform, make_transform, rotation_angle
from common.nclt import NcltSession
from common.ndt_map import NdtMap
from services.mcl.config import LookalikeConfig, MclConfig, ProposalConfig
from services.mcl.core import PRIOR_MIN, NdtMcl
from services.mcl.seeding import PosePrior, uniform_particles
from tests.mcl_fixtures import TinySim, make_tiny_sim, sim_available

FIXED_POS = np.diag([70.0, 70.0, 3.0])
FIXED_ORI = np.diag([0.0225, 0.0225, 0.25])


class Drive:
    """A test session's scans, ground truth and odometry, decoded once."""

    def __init__(self, root, date: str) -> None:  # type: ignore[no-untyped-def]
        s = NcltSession.open(root, date)
        self.scans = [s.scan(i).points_base for i in range(len(s))]
        self.T_map_base = s.T_map_base
        self.T_odom_base = s.T_odom_base
        self.stamps_ns = s.stamps_ns

    def __len__(self) -> int:
        return len(self.scans)

    def error(self, T: np.ndarray, k: int) -> tuple[float, float]:
        G = self.T_map_base[k]
        return float(np.linalg.norm(T[:3, 3] - G[:3, 3])), float(np.degrees(rotation_angle(T[:3, :3], G[:3, :3])))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinySim:
    if not sim_available():
        pytest.skip("services.sim is not installed")
    return make_tiny_sim(tmp_path_factory.getbasetemp() / "mcl_tiny_sim")


@pytest.fixture(scope="module")
def ndt_map(tiny: TinySim) -> NdtMap:
    return NdtMap.load(tiny.map_path)


@pytest.fixture(scope="module")
def winter(tiny: TinySim) -> Drive:
    return Drive(tiny.root, "2012-02-12")


@pytest.fixture(scope="module")
def spring(tiny: TinySim) -> Drive:
    return Drive(tiny.root, "2012-04-29")


def noisy_seed(d: Drive, k: int, rng: np.random.Generator, offset_m: float, pos_cov: np.ndarray,
               ori_cov: np.ndarray) -> PosePrior:
    """Ground truth moved `offset_m` horizontally in a random direction (new each call)."""
    G = d.T_map_base[k]
    a = rng.uniform(0.0, 2.0 * np.pi)
    T = make_transform(G[:3, :3], G[:3, 3] + offset_m * np.array([np.cos(a), np.sin(a), 0.0]))
    return PosePrior.from_pose(T, pos_cov, ori_cov, int(d.stamps_ns[k]))


def test_tracking_from_a_known_pose_stays_within_20cm_and_1deg(ndt_map: NdtMap, spring: Drive) -> None:
    mcl = NdtMcl(ndt_map, MclConfig(init="pose"), np.random.default_rng(0))
    mcl.initialise_pose(spring.T_map_base[0])
    worst = [0.0, 0.0]
    for k in range(len(spring)):
        est = mcl.update(spring.scans[k], int(spring.stamps_ns[k]), spring.T_odom_base[k])
        assert est.status == "localised" and est.T_map_base is not None and est.covariance is not None
        e, r = spring.error(est.T_map_base, k)
        worst = [max(worst[0], e), max(worst[1], r)]
        assert np.all(np.linalg.eigvalsh(est.covariance) >= -1e-12)
        assert est.n_particles == 500 and est.n_seeds == 0
    assert worst[0] < 0.2 and worst[1] < 1.0, f"worst tracking error {worst[0]:.3f} m, {worst[1]:.3f} deg"


def test_same_seed_same_output(ndt_map: NdtMap, winter: Drive) -> None:
    def run(seed: int) -> list[np.ndarray]:
        mcl = NdtMcl(ndt_map, MclConfig(init="fixed"), np.random.default_rng(seed))
        rng = np.random.default_rng(99)
        out = []
        for k in range(25):
            s = noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI)
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
            assert est.T_map_base is not None
            out.append(est.T_map_base)
        return out

    a, b, c = run(3), run(3), run(4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, z) for x, z in zip(a, c, strict=True))


def test_fixed_seeds_10m_off_localise_within_140_updates_in_19_of_20(ndt_map: NdtMap, spring: Drive) -> None:
    """The paper's fixed covariance (σ²x = σ²y = 70, σ²z = 3) around ground truth moved 10 m."""
    successes, updates_needed = 0, []
    for attempt in range(20):
        rng = np.random.default_rng(1000 + attempt)
        start = int(rng.integers(0, len(spring) - 140))
        mcl = NdtMcl(ndt_map, MclConfig(init="fixed"), np.random.default_rng(attempt))
        for n, k in enumerate(range(start, start + 140)):
            s = noisy_seed(spring, k, rng, 10.0, FIXED_POS, FIXED_ORI)
            est = mcl.update(spring.scans[k], int(spring.stamps_ns[k]), spring.T_odom_base[k], s)
            assert est.T_map_base is not None and est.n_seeds in (0, 500, 1000)
            if spring.error(est.T_map_base, k)[0] < 0.75:
                successes += 1
                updates_needed.append(n + 1)
                break
    assert successes >= 19, f"{successes}/20 localised; updates needed {updates_needed}"


class ScoredCounter:
    """Counts the particles the filter really weighs, independently of what it reports: a spy on the D2D
    kernel that sums the particles of every call made while weighing (NdtMcl._weigh; the screening of seed
    candidates and the look-alike check score poses too, and are not counted)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        import sys

        import services.mcl.core as core

        self.calls: list[int] = []
        real = core.score_particles

        def spy(R, t, soa, *args, **kwargs):  # type: ignore[no-untyped-def]
            if sys._getframe(2).f_code.co_name == "_weigh":  # kernel <- NdtMcl._score <- NdtMcl._weigh
                self.calls.append(len(t))
            return real(R, t, soa, *args, **kwargs)

        monkeypatch.setattr(core, "score_particles", spy)

    def take(self) -> int:
        n, self.calls = sum(self.calls), []
        return n


def test_gp_seeds_localise_and_weigh_500_plus_500(ndt_map: NdtMap, winter: Drive,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """`gp`: each update weighs the propagated N_sys2 = 500 plus N_sys1 = 500 fresh seeds (1000 seeds on the
    first update), resampled back to 500 (counted by a spy on the kernel, not by the filter's report); once
    localised the n_eff gate may drop an update's seeds and keep the 500. The filter localises and holds."""
    scored = ScoredCounter(monkeypatch)
    rng = np.random.default_rng(7)
    mcl = NdtMcl(ndt_map, MclConfig(init="gp"), np.random.default_rng(7))
    held, first = 0, None
    for n, k in enumerate(range(20, 160)):
        G = winter.T_map_base[k]
        noisy = make_transform(G[:3, :3] @ euler_to_matrix(0.0, 0.0, rng.normal(0, 0.05)),
                               G[:3, 3] + rng.normal(0, 2.0, 3) * [1, 1, 0.2])
        s = PosePrior.from_pose(noisy, np.diag([4.0, 4.0, 0.2]), np.diag([0.0025, 0.0025, 0.01]),
                                int(winter.stamps_ns[k]))
        was_localised = mcl.tracking  # localised, or on probation (confirm_sharp): the n_eff gate applies
        est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
        weighed = scored.take()
        expected = {1000} if n == 0 else ({1000, 500} if was_localised else {1000})
        assert weighed in expected, (n, weighed, mcl.status)
        assert est.n_particles == (weighed if est.resampled else 500)
        assert len(mcl.t) == 500
        e, _ = winter.error(est.T_map_base, k)  # type: ignore[arg-type]
        if first is None and e < 0.75:
            first = n
        if first is not None and n > first:
            held += e < 0.75
    assert first is not None and first < 20, f"first success at {first}"
    assert held >= 0.95 * (139 - first)
    assert mcl.status == "localised"


def test_neff_gate_keeps_the_propagated_set_and_its_weights(ndt_map: NdtMap, winter: Drive) -> None:
    """Once localised, an update whose propagated set keeps n_eff >= neff_gate·N (and that no seed beats) is
    not resampled: the set keeps its particles (no resampling duplicates) and its unequal weights, and the
    update's seeds are dropped. With neff_gate = 0 every update resamples. Tracking stays precise."""

    def run(gate: float) -> tuple[int, float]:
        rng = np.random.default_rng(11)
        mcl = NdtMcl(ndt_map, MclConfig(init="fixed", neff_gate=gate), np.random.default_rng(11))
        mcl.initialise_pose(winter.T_map_base[0])
        gated, worst = 0, 0.0
        for k in range(60):
            before = mcl.t.copy()
            s = noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI)
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
            worst = max(worst, winter.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
            if est.resampled:
                continue
            gated += 1
            assert len(mcl.t) == len(before) == 500  # the seeds were dropped, nothing was added
            assert len(np.unique(mcl.t, axis=0)) == 500  # no resampling duplicates: the propagated set itself
            assert np.ptp(mcl.log_w) > 1e-3  # unequal weights carried to the next update
            assert abs(np.logaddexp.reduce(mcl.log_w)) < 1e-9  # ... normalised
        return gated, worst

    gated, worst = run(MclConfig().neff_gate)
    assert gated >= 3, f"the gate kept the weights in only {gated} of 60 localised updates"
    assert worst < 0.2, f"tracking error {worst:.3f} m with the gate"
    assert run(0.0)[0] == 0


def test_uniform_baseline_localises_on_the_tiny_map(ndt_map: NdtMap, winter: Drive) -> None:
    R0, _ = uniform_particles(ndt_map.explored_positions)
    for start in (0, 120):
        mcl = NdtMcl(ndt_map, MclConfig(init="uniform"), np.random.default_rng(start))
        sizes, ok = [], None
        for n, k in enumerate(range(start, start + 140)):
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k])
            sizes.append(est.n_particles)
            if winter.error(est.T_map_base, k)[0] < 0.75:  # type: ignore[arg-type]
                ok = n
                break
        assert ok is not None, f"uniform from frame {start} did not localise in 140 updates"
        assert sizes[0] == len(R0) > 10000
        expect = [len(R0)]
        while len(expect) < len(sizes):
            expect.append(max(1000, int(0.6 * expect[-1])))
        assert sizes == expect  # ×0.6 per resampling down to 1000


def test_kidnap_is_detected_and_fixed_seeds_relocalise(ndt_map: NdtMap, winter: Drive) -> None:
    """Localised, then the scans jump 60 frames ahead while odometry stays continuous."""
    rng = np.random.default_rng(11)
    mcl = NdtMcl(ndt_map, MclConfig(init="fixed"), np.random.default_rng(11))
    mcl.initialise_pose(winter.T_map_base[0])
    frames = list(range(0, 60)) + list(range(120, 260))
    T_odom = winter.T_odom_base[0]
    statuses, errors = [], []
    for n, k in enumerate(frames):
        if n:
            prev = frames[n - 1]
            step = invert_transform(winter.T_odom_base[prev]) @ winter.T_odom_base[k] if k == prev + 1 else np.eye(4)
            T_odom = T_odom @ step
        s = noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI)
        est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), T_odom, s)
        statuses.append(est.status)
        errors.append(winter.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
    assert all(st == "localised" for st in statuses[:60]) and max(errors[:60]) < 0.2
    assert "lost" in statuses[60:65], statuses[58:66]
    back = [i for i in range(61, len(frames)) if statuses[i] == "localised" and errors[i] < 0.75]
    assert back and back[0] < 60 + 40, f"re-localised {back[0] - 60 if back else None} updates after the kidnap"
    assert all(e < 0.75 for e, st in zip(errors[back[0]:], statuses[back[0]:], strict=True) if st == "localised")


def test_initialising_until_a_seed_and_reset(ndt_map: NdtMap, winter: Drive) -> None:
    mcl = NdtMcl(ndt_map, MclConfig(init="gp"), np.random.default_rng(0))
    est = mcl.update(winter.scans[0], int(winter.stamps_ns[0]), winter.T_odom_base[0], None)
    assert est.status == "initialising" and est.T_map_base is None and est.covariance is None
    assert mcl.seedless_updates == 1 and mcl.n_particles == 0
    s = noisy_seed(winter, 1, np.random.default_rng(1), 1.0, np.eye(3), np.diag([0.01, 0.01, 0.05]))
    est = mcl.update(winter.scans[1], int(winter.stamps_ns[1]), winter.T_odom_base[1], s)
    assert est.status == "converging" and est.n_particles == 1000 and mcl.n_particles == 500
    mcl.reset(s)
    assert mcl.status == "converging" and mcl.n_particles == 1000
    assert np.linalg.norm(mcl.t.mean(axis=0) - s.position) < 0.2
    poses, w = mcl.particles(100)
    assert poses.shape == (100, 7) and poses.dtype == np.float32 and w.sum() == pytest.approx(1.0, rel=1e-5)
    mcl.reset()
    assert mcl.status == "initialising" and mcl.n_particles == 0
    pose_mode = NdtMcl(ndt_map, MclConfig(init="pose"), np.random.default_rng(0))
    assert pose_mode.update(winter.scans[0], 0, winter.T_odom_base[0]).status == "initialising"


def side_offset(T: np.ndarray, lateral_m: float) -> np.ndarray:
    """T moved lateral_m along its own y axis (left of the robot: off the road, beside the truth)."""
    return make_transform(T[:3, :3], T[:3, 3] + lateral_m * T[:3, 1])


@pytest.mark.parametrize("start, lateral_m", [(40, 5.0), (40, -5.0), (160, 5.0), (160, -5.0)])
def test_a_tight_cluster_5m_off_the_truth_is_found_out_and_lost(ndt_map: NdtMap, winter: Drive, start: int,
                                                                   lateral_m: float) -> None:
    """A tight set beside the truth (what a wrong convergence leaves) is trusted as `localised`: its own
    score sets the running reference, so only the absolute floor localised_min_score finds it out (it never
    scores over it, so the lower keeping floor lost_min_score, for proven locks, does not apply)."""

    def statuses(min_score: float) -> list[str]:
        mcl = NdtMcl(ndt_map, MclConfig(init="pose", localised_min_score=min_score), np.random.default_rng(start))
        mcl.initialise_pose(side_offset(winter.T_map_base[start], lateral_m))
        out = []
        for k in range(start, start + 8):
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k])
            assert est.T_map_base is not None and winter.error(est.T_map_base, k)[0] > 3.0  # still the wrong place
            out.append(est.status)
        return out

    cfg = MclConfig()
    with_floor = statuses(cfg.localised_min_score)
    assert "lost" in with_floor[: cfg.lost_patience + 1], with_floor
    assert statuses(0.0) == ["localised"] * 8  # without the floor it is trusted throughout


def test_the_reach_bound_keeps_a_tight_sets_published_pose_on_the_set(ndt_map: NdtMap, winter: Drive) -> None:
    """Three moves a round reach 2.8 m: a tight set 5 m off the truth then publishes a pose pulled 2-3 m towards
    the truth (a better place nearby), off its own set; with refine_reach_sigma the refined pose is published only
    within 3 spreads (at least 0.5 m) of the mode's mean, so it stays on the set."""

    def gaps(reach: float | None) -> list[float]:
        cfg = MclConfig(init="pose", refine_moves=3, refine_reach_sigma=reach, localised_min_score=0.0)
        mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(40))
        mcl.initialise_pose(side_offset(winter.T_map_base[40], 5.0))
        out = []
        for k in range(40, 48):
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k])
            assert est.T_map_base is not None
            out.append(float(np.linalg.norm(est.T_map_base[:3, 3] - mcl.t.mean(axis=0))))  # published vs its set
        return out

    assert max(gaps(None)) > 1.5
    assert max(gaps(3.0)) <= 0.55  # the tight set's 3 spreads are under the 0.5 m floor (+ the set's own mean shift)


def test_fixed_seeds_recover_from_a_wrong_tight_start(ndt_map: NdtMap, winter: Drive) -> None:
    """Started tight and 5 m off, `fixed` mode finds out, re-seeds and localises where the truth is."""
    rng = np.random.default_rng(21)
    mcl = NdtMcl(ndt_map, MclConfig(init="fixed"), np.random.default_rng(21))
    mcl.initialise_pose(side_offset(winter.T_map_base[40], 5.0))
    statuses, errors = [], []
    for k in range(40, 180):
        s = noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI)
        est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
        statuses.append(est.status)
        errors.append(winter.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
    assert "lost" in statuses[:5], statuses[:8]
    lost_at = statuses.index("lost")
    back = [i for i in range(lost_at, len(statuses)) if statuses[i] == "localised"]
    assert back, "never localised again"
    assert all(errors[i] < 0.75 for i in back), [(i, round(errors[i], 2)) for i in back if errors[i] >= 0.75]


def test_prior_offset_sigma_carries_priors_by_odometry_and_finds_a_look_alike(ndt_map: NdtMap,
                                                                              winter: Drive) -> None:
    """System 1's agreement with a pose (MclConfig.localised_prior_sigma): priors at the truth agree exactly
    with the truth over a window in which the robot drove metres (each prior carried back by odometry);
    priors 10 m off in random directions agree within 1σ of the fixed covariance; a pose one container row
    (21 m) beside the truth is > 2σ off."""
    for offset_m, truth_below in ((0.0, 0.05), (10.0, 1.0)):
        rng = np.random.default_rng(5)
        mcl = NdtMcl(ndt_map, MclConfig(init="fixed"), np.random.default_rng(5))
        ks = range(40, 40 + mcl.cfg.prior_window + 2)
        for k in ks:
            assert np.isnan(mcl.prior_offset_sigma(winter.T_map_base[k], winter.T_odom_base[k])) == (k < 45)
            s = noisy_seed(winter, k, rng, offset_m, FIXED_POS, FIXED_ORI)
            mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
        k = ks[-1]
        driven = np.linalg.norm(winter.T_map_base[k][:3, 3] - winter.T_map_base[k - mcl.cfg.prior_window + 1][:3, 3])
        assert driven > 2.0  # the window spans a drive: carrying priors by odometry matters
        G = winter.T_map_base[k]
        assert mcl.prior_offset_sigma(G, winter.T_odom_base[k]) < truth_below
        assert mcl.prior_offset_sigma(side_offset(G, 21.0), winter.T_odom_base[k]) > 2.0


def test_a_tight_look_alike_system_1_disagrees_with_is_not_declared(ndt_map: NdtMap, winter: Drive) -> None:
    """A tight set 20 m behind the truth on the road (where the tiny world's scan matches well enough to be
    trusted once the score floor is off): fixed-mode seeds around the truth (10 m off, random directions)
    disagree with it; without the agreement gate it is declared `localised` there, with it nothing wrong is
    declared, the set is dropped once System 1's disagreement is evidence (PRIOR_MIN priors: before that the
    agreement is nan, which drops nothing, so that a set tight on the truth is not thrown away either), and the
    filter re-seeds and localises at the truth, for good (measured: dropped at update 9, localised from 32). The
    disagreement counts because System 1's place, the truth, explains the scan as well as the look-alike
    (prior_proposal; its counterpart, a far place that does not: the test after the next)."""
    start = 160
    T0 = winter.T_map_base[start]
    T_behind = make_transform(T0[:3, :3], T0[:3, 3] - 20.0 * T0[:3, 0])

    # the score floor, confirm_sharp and the look-alike check off, the estimate by the heaviest particle: the
    # agreement alone decides
    without = run_behind(ndt_map, winter, start, T_behind, prior_sigma=0.0, lookalike_m=0.0)
    declared = [i for i, (st, e, _) in enumerate(without) if st == "localised" and e > 15.0]
    assert len(declared) >= 3 and declared == list(range(declared[0], declared[-1] + 1))  # the look-alike trusted
    # until the heaviest particle is a seed at the truth: the estimate jumps 20 m, which ends the lock at once
    # (lost_jump_m; before that rule the look-alike stayed `localised` for 20 updates and more, jumps and all)
    assert without[declared[-1] + 1][0] == "lost" and without[declared[-1] + 1][1] < 15.0
    gated = run_behind(ndt_map, winter, start, T_behind, prior_sigma=1.75, lookalike_m=0.0)
    assert not [(i, round(e, 1)) for i, (st, e, _) in enumerate(gated) if st == "localised" and e > 0.75]
    dropped = next(i for i, (_, e, _) in enumerate(gated) if e < 15.0)
    assert PRIOR_MIN <= dropped < PRIOR_MIN + 2 * MclConfig().lost_patience, dropped  # on evidence, then at once
    first = next(i for i, (st, _, _) in enumerate(gated) if st == "localised")
    assert first <= len(gated) - 5 and all(st == "localised" for st, _, _ in gated[first:])  # at the truth


def test_a_tight_right_set_is_not_dropped_before_system_1_can_agree(ndt_map: NdtMap, winter: Drive) -> None:
    """A set tight on the truth from the first update, seeds 3 m around the truth: for the first PRIOR_MIN - 1
    updates System 1's agreement is nan (too few priors), which must keep the set from being declared but not
    drop it (a mode is dropped on evidence of disagreement only). The set is never re-seeded from scratch and
    stays on the truth; before, it was dropped after lost_patience such updates and re-seeded wholly at the
    4th (on the campus, the first jitter of 15 attempts that succeeded at their first update but did not hold)."""
    start = 160
    rng = np.random.default_rng(start)
    cfg = MclConfig(init="fixed", localised_min_score=0.0, confirm_sharp=False, mode_keep=False,
                    lookalike=LookalikeConfig(radius_m=0.0))
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(start))
    mcl.reset(PosePrior.from_pose(winter.T_map_base[start], np.diag([0.01, 0.01, 0.0025]), np.diag([1e-5, 1e-5, 1e-4]),
                                  0))
    seeded, errors, offsets = [], [], []
    for k in range(start, start + 12):
        s = noisy_seed(winter, k, rng, 3.0, np.diag([9.0, 9.0, 1.0]), FIXED_ORI)
        est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
        seeded.append(est.n_seeds)
        errors.append(winter.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
        offsets.append(est.prior_offset_sigma)
    assert all(math.isnan(o) for o in offsets[:PRIOR_MIN - 1]) and not math.isnan(offsets[PRIOR_MIN])
    assert max(seeded) < cfg.n_sys1 + cfg.n_sys2, seeded  # no update started the set over
    assert max(errors) < 0.75, errors


def test_a_right_set_is_kept_while_system_1_flips_to_a_place_the_scan_does_not_support(ndt_map: NdtMap,
                                                                                        winter: Drive) -> None:
    """A set tight on the truth; System 1 (gp priors, 2 m σ) alternates between the truth (1 m off) and a place on
    the route far behind, so the mean of its offsets disagrees with the set by many σ (what the campus's
    2012-12-01 stretch does, 140-190 m off). Its far place explains the scan much worse than the set, so the
    disagreement is not counted (prior_proposal) and the set stays on the truth; with the check off (radius 0)
    the same filter drops the right mode and the estimate leaves the truth."""
    start = 160
    far = 160  # frames behind: 25 m back along the route (the tiny world is a small loop)

    def run(radius_m: float) -> tuple[list[float], list[float]]:
        rng = np.random.default_rng(start)
        cfg = MclConfig(init="gp", localised_min_score=0.0, confirm_sharp=False,
                        lookalike=LookalikeConfig(radius_m=0.0), prior_proposal=ProposalConfig(radius_m=radius_m))
        mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(start))
        mcl.reset(PosePrior.from_pose(winter.T_map_base[start], np.diag([0.01, 0.01, 0.0025]),
                                      np.diag([1e-5, 1e-5, 1e-4]), 0))
        errors, offsets = [], []
        for i, k in enumerate(range(start, start + 16)):
            if i % 2:
                s = PosePrior.from_pose(winter.T_map_base[k - far], np.diag([4.0, 4.0, 1.0]), FIXED_ORI,
                                        int(winter.stamps_ns[k]))
            else:
                s = noisy_seed(winter, k, rng, 1.0, np.diag([4.0, 4.0, 1.0]), FIXED_ORI)
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
            errors.append(winter.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
            offsets.append(est.prior_offset_sigma)
        return errors, offsets

    kept, offsets = run(ProposalConfig().radius_m)
    gap = np.linalg.norm(winter.T_map_base[start][:2, 3] - winter.T_map_base[start - far][:2, 3])
    assert gap > 20.0, gap
    assert min(offsets[PRIOR_MIN:]) > 3 * MclConfig().localised_prior_sigma, offsets  # System 1 disagrees
    assert max(kept) < 0.75, kept
    dropped, _ = run(0.0)
    assert max(dropped) > 5.0, dropped


def run_behind(ndt_map: NdtMap, winter: Drive, start: int, T_start: NDArray[np.float64], prior_sigma: float,
               lookalike_m: float) -> list[tuple[str, float, float]]:
    """40 updates of a `fixed` filter started as a tight set at T_start, seeds 10 m around the truth; the score
    floor and confirm_sharp off, the estimate by the heaviest particle. (status, error m, lookalike_margin)."""
    rng = np.random.default_rng(start)
    cfg = MclConfig(init="fixed", localised_min_score=0.0, localised_prior_sigma=prior_sigma, confirm_sharp=False,
                    mode_keep=False, lookalike=LookalikeConfig(radius_m=lookalike_m))
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(start))
    mcl.reset(PosePrior.from_pose(T_start, np.diag([0.01, 0.01, 0.0025]), np.diag([1e-5, 1e-5, 1e-4]), 0))
    out = []
    for k in range(start, start + 40):
        s = noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI)
        est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
        out.append((est.status, winter.error(est.T_map_base, k)[0], est.lookalike_margin))  # type: ignore[arg-type]
    return out


def test_the_look_alike_check_refuses_a_tight_lock_20_m_off_and_moves_to_the_truth(ndt_map: NdtMap,
                                                                                   winter: Drive) -> None:
    """The same tight look-alike 20 m behind, System 1's agreement gate off: the look-alike check finds the
    truth scoring better at the declaration, refuses it and moves the set there; nothing wrong is declared and
    the filter is localised at the truth from then on, within a few updates."""
    start = 160
    T0 = winter.T_map_base[start]
    T_behind = make_transform(T0[:3, :3], T0[:3, 3] - 20.0 * T0[:3, 0])
    checked = run_behind(ndt_map, winter, start, T_behind, prior_sigma=0.0, lookalike_m=50.0)
    assert not [(i, round(e, 1)) for i, (st, e, _) in enumerate(checked) if st == "localised" and e > 0.75]
    refused = [i for i, (_, _, m) in enumerate(checked) if m > LookalikeConfig().margin]
    assert refused and refused[0] < 10, refused  # refused at its first declaration
    first_right = next(i for i, (st, e, _) in enumerate(checked) if st == "localised" and e < 0.75)
    assert first_right < refused[0] + 8
    assert all(st == "localised" and e < 0.75 for st, e, _ in checked[first_right:])


def test_a_right_lock_among_unmapped_structure_is_kept_above_lost_min_score(ndt_map: NdtMap, spring: Drive) -> None:
    """Tracking at the truth, a proven lock (10 updates of clean scans, exact score ~0.75), then more and more
    of the scan is structure the map never saw (a copy of everything within r raised 4 m, r growing to 20 m
    over 20 updates: the exact score at the truth sinks to ~0.45, as on the held-out routes; the relative
    fall that detects a kidnap is relaxed here, lost_score_ratio 0.3, so that the floors alone decide): the
    declaring floor localised_min_score (0.6) as the keeping floor throws the right lock away (`lost`); a
    lower lost_min_score keeps it within 0.2 m."""

    def run(keep_floor: float | None) -> tuple[list[str], list[float], list[float]]:
        cfg = MclConfig(init="pose", localised_min_score=0.6, lost_min_score=keep_floor, lost_score_ratio=0.3)
        mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(0))
        mcl.initialise_pose(spring.T_map_base[0])
        st, sc, er = [], [], []
        for k in range(40):
            p = spring.scans[k]
            r = 20.0 * min(1.0, max(0, k - 10) / 20)
            p = np.concatenate([p, p[np.linalg.norm(p[:, :2], axis=1) < r] + np.float32([0.0, 0.0, 4.0])])
            est = mcl.update(p, int(spring.stamps_ns[k]), spring.T_odom_base[k])
            st.append(est.status)
            sc.append(est.score)
            er.append(spring.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
        return st, sc, er

    st, sc, er = run(None)
    assert st[:10] == ["localised"] * 10 and min(sc[:10]) > 0.6 and np.median(sc[30:]) < 0.5
    assert "lost" in st and max(er[: st.index("lost") + 1]) < 0.3
    st, sc, er = run(0.35)
    assert st == ["localised"] * 40 and max(er) < 0.2


def test_confirm_sharp_publishes_localised_only_on_an_exact_score_over_the_floor(ndt_map: NdtMap,
                                                                                 winter: Drive) -> None:
    """confirm_sharp: the tight mode is tracked as localised but reported `converging` until an exact (sharp)
    score reaches localised_min_score; without it the first `localised` is declared on the annealed score."""

    def first_localised(confirm: bool) -> tuple[int, bool, float, float]:
        rng = np.random.default_rng(3)
        cfg = MclConfig(init="fixed", confirm_sharp=confirm)
        mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(3))
        for n, k in enumerate(range(20, 160)):
            s = noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI)
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
            if est.status == "localised":
                return n, est.sharp, est.score, winter.error(est.T_map_base, k)[0]  # type: ignore[arg-type]
        raise AssertionError("never localised")

    n0, sharp0, _, _ = first_localised(False)
    n1, sharp1, score1, err1 = first_localised(True)
    assert not sharp0  # declared on the annealed score
    assert sharp1 and score1 >= MclConfig().localised_min_score and err1 < 0.75 and n1 > n0


def test_mode_keep_stays_with_the_heavier_mode_not_the_heaviest_particle(ndt_map: NdtMap) -> None:
    """The estimate's mode: one heavy particle 20 m away (a fresh seed on a look-alike) against a cluster
    holding most of the weight where the last estimate was. By the heaviest particle (the original rule)
    the estimate jumps to the lone particle; with mode_keep it stays with the cluster carried by odometry."""
    from services.mcl.core import WeighedSet

    rng = np.random.default_rng(0)
    n = 400
    t = np.concatenate([rng.normal(0.0, 0.2, (n, 3)), [[20.0, 0.0, 0.0]]])
    R = np.repeat(np.eye(3)[None], n + 1, axis=0)
    w_first = np.full(n + 1, 1.0 / (n + 1))
    w = np.concatenate([np.full(n, 0.8 / n), [0.2]])  # the lone particle is the heaviest single one
    odom0, odom1 = np.eye(4), make_transform(np.eye(3), np.array([0.5, 0.0, 0.0]))
    t1 = t + np.array([0.5, 0.0, 0.0]) * (np.arange(n + 1) < n)[:, None]  # the cluster drove 0.5 m
    for keep, expect_x in ((False, 20.0), (True, 0.5)):
        mcl = NdtMcl(ndt_map, MclConfig(init="fixed", mode_keep=keep), np.random.default_rng(0))
        mcl._estimate(WeighedSet(R, t, w_first, float(n), 0.7, 0, False), odom0, mcl._carried_last_mode(odom0))
        mode = mcl._estimate(WeighedSet(R, t1, w, 10.0, 0.7, 0, False), odom1, mcl._carried_last_mode(odom1))
        assert abs(mode.T_map_base[0, 3] - expect_x) < 0.1, (keep, mode.T_map_base[:3, 3])


def test_mode_switch_ratio_leaves_the_carried_mode_only_for_a_clearly_heavier_one(ndt_map: NdtMap) -> None:
    """Two clusters, the last estimate's (carried by odometry) and one 20 m away. With ratio 1 the estimate takes
    the heavier one, 0.6 against 0.4; with ratio 2 it stays until the other holds more than twice its weight."""
    from services.mcl.core import WeighedSet

    rng = np.random.default_rng(0)
    n = 200
    t = np.concatenate([rng.normal(0.0, 0.2, (n, 3)), rng.normal(0.0, 0.2, (n, 3)) + [20.0, 0.0, 0.0]])
    R = np.repeat(np.eye(3)[None], 2 * n, axis=0)
    w_first = np.concatenate([np.full(n, 0.9 / n), np.full(n, 0.1 / n)])  # the first estimate: the near cluster

    def second_x(ratio: float, far_weight: float) -> float:
        mcl = NdtMcl(ndt_map, MclConfig(init="fixed", mode_switch_ratio=ratio), np.random.default_rng(0))
        mcl._estimate(WeighedSet(R, t, w_first, float(n), 0.7, 0, False), np.eye(4), mcl._carried_last_mode(np.eye(4)))
        w = np.concatenate([np.full(n, (1.0 - far_weight) / n), np.full(n, far_weight / n)])
        mode = mcl._estimate(WeighedSet(R, t, w, float(n), 0.7, 0, False), np.eye(4), mcl._carried_last_mode(np.eye(4)))
        return float(mode.T_map_base[0, 3])

    assert abs(second_x(1.0, 0.6) - 20.0) < 0.1
    assert abs(second_x(2.0, 0.6)) < 0.1
    assert abs(second_x(2.0, 0.7) - 20.0) < 0.1  # 0.7 > 2 x 0.3


def test_prior_keep_loses_a_lock_on_a_look_alike_system_1_disagrees_with(ndt_map: NdtMap, winter: Drive) -> None:
    """Started `localised` on the look-alike 20 m behind the truth (score floor off): without prior_keep the
    wrong lock is kept throughout; with it System 1's disagreement grows as priors accumulate and makes it
    `lost`, and nothing wrong is `localised` after that."""
    start = 160
    T0 = winter.T_map_base[start]

    def run(keep: bool) -> tuple[list[str], list[float]]:
        rng = np.random.default_rng(start)
        # the jump rule off (lost_jump_m): at the first update a seed cluster at the truth outweighs the lock for
        # that update alone, and the jump back would lose the lock whatever prior_keep says
        cfg = MclConfig(init="fixed", localised_min_score=0.0, localised_prior_sigma=1.75, prior_keep=keep,
                        lost_jump_m=1e6)
        mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(start))
        mcl.initialise_pose(make_transform(T0[:3, :3], T0[:3, 3] - 20.0 * T0[:3, 0]))
        st, er = [], []
        for k in range(start, start + 30):
            s = noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI)
            est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k], s)
            st.append(est.status)
            er.append(winter.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
        return st, er

    st, er = run(False)
    assert st == ["localised"] * 30 and sum(e > 15.0 for e in er) >= 25
    st, er = run(True)
    assert "lost" in st[:20], st
    lost_at = st.index("lost")
    assert not [(i, round(e, 1)) for i, (s, e) in enumerate(zip(st, er, strict=True))
                if i > lost_at and s == "localised" and e > 0.75]


def run_seeded(ndt_map: NdtMap, d: Drive, cfg: MclConfig, start: int = 20,
               n: int = 60) -> list[tuple[str, NDArray[np.float64] | None, float]]:
    """n updates of a filter from seeds 10 m around the truth (new noise per scan, the same for every config):
    (status, published pose, lookalike_margin) per update."""
    rng = np.random.default_rng(start)
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(start))
    out = []
    for k in range(start, start + n):
        est = mcl.update(d.scans[k], int(d.stamps_ns[k]), d.T_odom_base[k],
                         noisy_seed(d, k, rng, 10.0, FIXED_POS, FIXED_ORI))
        out.append((est.status, est.T_map_base, est.lookalike_margin))
    return out


def test_a_decisive_look_alike_check_changes_nothing(ndt_map: NdtMap, winter: Drive) -> None:
    """Where every declaration's lock leads the places around it (the tiny world has no look-alikes), the
    filter with the check equals the filter without it, status for status and pose for pose: the check draws
    no random numbers and leaves the set alone."""
    on = run_seeded(ndt_map, winter, MclConfig(init="fixed"))
    off = run_seeded(ndt_map, winter, MclConfig(init="fixed", lookalike=LookalikeConfig(radius_m=0.0)))
    checks = [m for _, _, m in on if np.isfinite(m)]
    assert checks and max(checks) < -LookalikeConfig().lead  # it ran, and every check was decisive
    assert [s for s, _, _ in on] == [s for s, _, _ in off]
    assert "localised" in [s for s, _, _ in on]
    for (_, a, _), (_, b, _) in zip(on, off, strict=True):
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            np.testing.assert_array_equal(a, b)


def test_an_ambiguous_check_withholds_the_declaration_and_is_repeated_every_recheck_after(
        ndt_map: NdtMap, winter: Drive, monkeypatch: pytest.MonkeyPatch) -> None:
    """The search replaced by one that always finds a place as good as the lock (an exact copy of the world
    30 m away; the filter runs for real): `localised` is never declared, the lock is checked again every
    recheck_after updates (not every update: 20 ms each), each withheld declaration is counted, and the set is
    not moved. A place that wins (margin 0.2) is counted as a move instead, and the set goes to it."""
    import services.mcl.core as core
    from services.mcl.lookalike import LookalikeResult

    calls: list[int] = []
    gain = {"margin": 0.0}

    def twin(score, soa, n_cells, T_lock, best, cfg, exclude_m):  # type: ignore[no-untyped-def]
        calls.append(len(calls))
        T = T_lock.copy()
        T[0, 3] += 30.0
        return LookalikeResult(T, best + gain["margin"], gain["margin"])

    monkeypatch.setattr(core, "lookalike_check", twin)
    cfg = MclConfig(init="fixed")
    rng = np.random.default_rng(20)
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(20))
    checked_at, statuses, errors = [], [], []
    for n, k in enumerate(range(20, 80)):
        est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k],
                         noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI))
        statuses.append(est.status)
        errors.append(winter.error(est.T_map_base, k)[0])  # type: ignore[arg-type]
        if np.isfinite(est.lookalike_margin):
            checked_at.append(n)
    assert "localised" not in statuses
    assert len(checked_at) >= 3 and mcl.lookalike_deferred == len(checked_at) == len(calls)
    assert min(np.diff(checked_at)) >= cfg.lookalike.recheck_after
    assert mcl.lookalike_moves == 0 and min(errors[checked_at[0]:]) < 0.75  # the set stayed on the truth
    # a winning place: the set moves 30 m to it at the first declaration
    gain["margin"] = 0.2
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(20))
    rng = np.random.default_rng(20)
    for k in range(20, 80):
        est = mcl.update(winter.scans[k], int(winter.stamps_ns[k]), winter.T_odom_base[k],
                         noisy_seed(winter, k, rng, 10.0, FIXED_POS, FIXED_ORI))
        if mcl.lookalike_moves:
            assert est.status == "converging" and 29.0 < winter.error(est.T_map_base, k)[0] < 31.0
            break
    assert mcl.lookalike_moves == 1


def test_the_refined_estimate_is_centimetres_off_while_the_set_still_converges(ndt_map: NdtMap,
                                                                                winter: Drive) -> None:
    """The same seeds with and without the estimate's refinement (refine_cells): on the updates where the set has
    found the right place but is still converging (the mean within 1 m, not yet `localised`), the refined pose
    is within 0.2 m, at most half the mean's median error; once the set is tight the mean is published
    (nothing to gain), and the filter localises as without it."""
    on = run_seeded(ndt_map, winter, MclConfig(init="gp"))
    off = run_seeded(ndt_map, winter, MclConfig(init="gp", refine_cells=0))
    e_on, e_off = ([winter.error(p, 20 + i)[0] if p is not None else math.inf for i, (_, p, _) in enumerate(r)]
                   for r in (on, off))
    near = [i for i, (s, _, _) in enumerate(off) if s == "converging" and e_off[i] < 1.0]
    assert len(near) >= 5
    assert max(e_on[i] for i in near) < 0.2
    assert np.median([e_on[i] for i in near]) <= 0.5 * np.median([e_off[i] for i in near])
    assert "localised" in [s for s, _, _ in on]
    tight = [i for i, (s, _, _) in enumerate(off) if s == "localised"][-10:]
    assert max(e_on[i] for i in tight) < 0.1
