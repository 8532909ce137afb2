"""System 2 with a multimodal prior (issue 12): seed particles shared among the components by weight, each
drawn around its own mean with its own covariance (or the fixed one); a unimodal prior draws exactly as before;
the System 1 agreement test accepts a mode that any component keeps saying."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.geometry import make_transform, matrix_to_quat, quat_to_matrix
from common.ndt_map import NdtMap
from services.mcl.config import MclConfig
from services.mcl.core import NdtMcl
from services.mcl.seeding import PosePrior, sample_gaussian, sample_seed

TINY_MAP = Path(__file__).resolve().parents[1] / "recordings" / "regression" / "tiny_map.npz"
ID_Q = np.array([0.0, 0.0, 0.0, 1.0])
OCOV = np.diag([1e-4, 1e-4, 0.01])


def three_places() -> PosePrior:
    yaw_q = matrix_to_quat(quat_to_matrix(np.array([0.0, 0.0, np.sin(0.5), np.cos(0.5)])))
    return PosePrior.mixture(np.array([0.6, 0.3, 0.1]), np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0, 80, 0]]),
                             np.stack([np.diag([1.0, 4.0, 0.01]), np.diag([9.0, 1.0, 0.01]), np.eye(3)]),
                             np.stack([ID_Q, yaw_q, ID_Q]), np.stack([OCOV] * 3), 7)


def test_a_unimodal_prior_draws_exactly_as_before() -> None:
    prior = PosePrior(np.array([1.0, 2.0, 0.0]), np.diag([1.0, 2.0, 0.1]), ID_Q, OCOV, 5)
    assert prior.n_components == 1 and np.array_equal(prior.positions, prior.position[None])
    R, t = sample_seed(prior, 300, np.random.default_rng(3))
    R0, t0 = sample_gaussian(prior.T_map_base, prior.position_cov, prior.orientation_cov, 300, np.random.default_rng(3))
    assert np.array_equal(R, R0) and np.array_equal(t, t0)  # same random stream: old recordings replay unchanged


def test_seeds_are_shared_by_weight_and_drawn_around_each_component() -> None:
    prior = three_places()
    n = 20_000
    R, t = sample_seed(prior, n, np.random.default_rng(0))
    assert len(t) == n == len(R)
    group = np.argmin(np.linalg.norm(t[:, None, :2] - prior.positions[None, :, :2], axis=2), axis=1)
    for k in range(3):
        w = float(prior.weights[k])
        share = np.mean(group == k)
        assert abs(share - w) < 4 * np.sqrt(w * (1 - w) / n), (k, share)
        tk = t[group == k]
        np.testing.assert_allclose(tk.mean(0), prior.positions[k], atol=0.1)
        # sampling error of a covariance entry ~ 1/sqrt(n_k): 2 000 draws for the lightest component
        np.testing.assert_allclose(np.cov(tk.T), prior.position_covs[k], rtol=0.1, atol=4 / np.sqrt(len(tk)))
    # orientation around each component's own: component 1 is turned 1 rad
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    assert abs(np.median(yaw[group == 1]) - 1.0) < 0.01 and abs(np.median(yaw[group == 0])) < 0.01
    # fixed mode: the given covariance around every component's mean
    _, tf = sample_seed(prior, n, np.random.default_rng(1), position_cov=np.diag([0.25, 0.25, 0.01]))
    gf = np.argmin(np.linalg.norm(tf[:, None, :2] - prior.positions[None, :, :2], axis=2), axis=1)
    for k in range(3):
        np.testing.assert_allclose(np.cov(tf[gf == k].T)[:2, :2], np.diag([0.25, 0.25]), rtol=0.15, atol=0.01)


def test_the_agreement_test_accepts_a_place_any_component_keeps_saying() -> None:
    """A filter whose mode is at the second component: multimodal priors agree with it (σ small), the same
    priors cut to their heaviest component disagree (σ large, the mode would be dropped)."""
    cfg = MclConfig(init="gp")
    mcl = NdtMcl(NdtMap.load(TINY_MAP), cfg, np.random.default_rng(0))
    multi = three_places()
    top_only = PosePrior(multi.position, multi.position_cov, multi.quaternion, multi.orientation_cov, 7)
    T_odom = np.eye(4)
    at_second = make_transform(np.eye(3), np.array([50.5, 0.3, 0.0]))
    for prior, expect_small in ((multi, True), (top_only, False)):
        mcl._priors.clear()
        for _ in range(cfg.prior_window):
            mcl._remember_prior(prior, T_odom)
        s = mcl.prior_offset_sigma(at_second, T_odom)
        assert (s < cfg.localised_prior_sigma) == expect_small, (s, expect_small)
    assert mcl.prior_offset_sigma(make_transform(np.eye(3), np.zeros(3)), T_odom) < 0.1  # at the heaviest


def test_a_component_too_light_to_count_does_not_agree() -> None:
    """The third place weighs 0.1 of the seed: at the default floor (prior_min_weight 0.1) it agrees with a mode
    there; above it, it is not heard (σ large) — the heavier two still agree with their own places."""
    at_third = make_transform(np.eye(3), np.array([0.2, 80.3, 0.0]))
    at_second = make_transform(np.eye(3), np.array([50.5, 0.3, 0.0]))
    for floor, third_agrees in ((0.1, True), (0.2, False)):
        cfg = MclConfig(init="gp", prior_min_weight=floor)
        mcl = NdtMcl(NdtMap.load(TINY_MAP), cfg, np.random.default_rng(0))
        for _ in range(cfg.prior_window):
            mcl._remember_prior(three_places(), np.eye(4))
        assert (mcl.prior_offset_sigma(at_third, np.eye(4)) < cfg.localised_prior_sigma) == third_agrees
        assert mcl.prior_offset_sigma(at_second, np.eye(4)) < cfg.localised_prior_sigma
    # a floor above every weight still hears the heaviest component
    mcl = NdtMcl(NdtMap.load(TINY_MAP), MclConfig(init="gp", prior_min_weight=1.0), np.random.default_rng(0))
    for _ in range(10):
        mcl._remember_prior(three_places(), np.eye(4))
    assert mcl.prior_offset_sigma(make_transform(np.eye(3), np.zeros(3)), np.eye(4)) < 0.1


def test_the_mcl_node_takes_every_component_of_a_v2_seed() -> None:
    from common.messages import PoseSeed, SeedComponent
    from services.mcl.node import seed_from_message

    prior = three_places()
    comps = [SeedComponent(weight=float(w), position=p, position_cov=c, quaternion=q, orientation_cov=o)
             for w, p, c, q, o in zip(prior.weights, prior.positions, prior.position_covs, prior.quaternions,
                                      prior.orientation_covs, strict=True)]
    seed = PoseSeed.decode(PoseSeed.from_components(stamp_ns=7, source_stamp_ns=7, components=comps,
                                                    world_id="w").encode())
    got = seed_from_message(seed)
    assert got.n_components == 3 and got.source_stamp_ns == 7
    for name in ("weights", "positions", "position_covs", "quaternions", "orientation_covs"):
        np.testing.assert_allclose(getattr(got, name), getattr(prior, name))
    one = seed_from_message(PoseSeed(stamp_ns=7, source_stamp_ns=7, position=prior.position,
                                     position_cov=prior.position_cov, quaternion=prior.quaternion,
                                     orientation_cov=prior.orientation_cov, world_id="w"))
    assert one.n_components == 1 and np.array_equal(one.position, prior.position)


def test_a_clipped_offset_hears_one_far_prior_as_one_vote() -> None:
    """Nine priors at the mode and one 40 m off (a seed wholly on a look-alike): unclipped, that one prior moves
    the mean past localised_prior_sigma (the right mode would be dropped); clipped at 5σ it is one vote of ten.
    A mode every prior disagrees with still disagrees when clipped."""
    cov = np.diag([1.0, 1.0, 0.01])
    near = PosePrior(np.zeros(3), cov, ID_Q, OCOV, 1)
    far = PosePrior(np.array([40.0, 0.0, 0.0]), cov, ID_Q, OCOV, 1)
    at_mode = make_transform(np.eye(3), np.array([0.2, 0.1, 0.0]))
    far_away = make_transform(np.eye(3), np.array([-30.0, 5.0, 0.0]))
    sigma = {}
    for clip in (None, 5.0):
        cfg = MclConfig(init="gp", prior_offset_clip=clip)
        mcl = NdtMcl(NdtMap.load(TINY_MAP), cfg, np.random.default_rng(0))
        for prior in [near] * 6 + [far] + [near] * 3:
            mcl._remember_prior(prior, np.eye(4))
        sigma[clip] = (mcl.prior_offset_sigma(at_mode, np.eye(4)), mcl.prior_offset_sigma(far_away, np.eye(4)))
    limit = MclConfig().localised_prior_sigma
    assert sigma[None][0] > limit > sigma[5.0][0]  # 3.8σ unclipped, 0.33σ clipped
    v = np.array([39.8, -0.1])  # the far prior's offset from the mode, clipped to 5σ along it
    expected = np.linalg.norm(0.9 * np.array([-0.2, -0.1]) + 0.1 * 5.0 * v / np.linalg.norm(v))
    assert sigma[5.0][0] == pytest.approx(expected, abs=1e-5)
    assert sigma[5.0][1] > limit and sigma[None][1] > limit  # every prior far from it: it still disagrees
