"""Validated configs of System 2, the NDT-MCL filter (DESIGN §7 mcl; the map build's is common.ndt_map.NdtMapConfig).

Defaults are the paper's where it gives a number (500 nominal particles, up to 1000 with seeds; the fixed
covariance σ²x = σ²y = 70, σ²z = 3; orientation σ² 0.0225 roll/pitch, 0.25 yaw; the uniform baseline's
3×3×3 grid at 0.2 m, 8 yaws, ×0.6 per resampling down to 1000) and hyloc's choice, named as such,
elsewhere. `--dump-config` prints them; artifacts and results store them.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.config import ServiceConfig


class MotionConfig(ServiceConfig):
    """Odometry motion model noise (see services.mcl.motion): std = floor + a·|Δt| + b·|Δθ| per axis."""

    trans_per_m: float = Field(default=0.10, ge=0, description="x/y std per metre travelled")
    trans_per_rad: float = Field(default=0.05, ge=0, description="x/y std (m) per radian turned")
    z_per_m: float = Field(default=0.02, ge=0, description="z std per metre travelled")
    rot_per_rad: float = Field(default=0.10, ge=0, description="yaw std per radian turned")
    rot_per_m: float = Field(default=0.02, ge=0, description="yaw std (rad) per metre travelled")
    tilt_per_m: float = Field(default=0.01, ge=0, description="roll/pitch std (rad) per metre travelled")
    floor_xy: float = Field(default=0.02, ge=0, description="x/y std (m) per update even at standstill")
    floor_z: float = Field(default=0.01, ge=0, description="z std (m) per update")
    floor_yaw: float = Field(default=0.004, ge=0, description="yaw std (rad) per update")
    floor_tilt: float = Field(default=0.003, ge=0, description="roll/pitch std (rad) per update")
    unlocalised_gain: float = Field(
        default=8.0, ge=1.0,
        description="noise multiplier while not localised: the set explores around partial matches")


class ScoreConfig(ServiceConfig):
    """Scan -> NDT cells and the D2D score -> weight (see services.mcl.ndt_score)."""

    scan_min_points: int = Field(default=3, ge=3, description="points a scan voxel needs to become a cell")
    scan_min_range: float = Field(default=1.5, ge=0, description="m; closer points are the robot")
    scan_max_range: float = Field(default=80.0, gt=0, description="m")
    max_scan_cells: int = Field(default=400, ge=10,
                                description="random subset of scan cells scored per update (speed)")
    outlier_ratio: float = Field(default=0.55, gt=0, lt=1,
                                 description="Magnusson's outlier ratio that sets the D2D constants d1, d2")
    temperature: float = Field(
        default=0.1, gt=0,
        description="log w = (s - s_max) / temperature, s = score per scan cell normalised to [0, 1]")
    temperature_localised: float = Field(
        default=0.05, gt=0, description="the temperature once localised (sharper: precise tracking)")
    anneal_trans_std: float = Field(
        default=0.3, ge=0,
        description="while not localised: the particles' translation uncertainty (m) carried into the score")
    anneal_rot_std: float = Field(
        default=0.03, ge=0,
        description="while not localised: their rotation uncertainty (rad); a cell at range r gets r·this more")
    threads: int = Field(default=1, ge=1, description="numba threads of the kernel (1: the CPU-time figure)")


class PlaceSearchConfig(ServiceConfig):
    """A search of the ground around a pose for the place that explains a scan best (services.mcl.lookalike
    .best_place): a coarse grid, its best distinct places refined by pattern search."""

    radius_m: float = Field(default=8.0, ge=0, description="search within this (m) of the centre (0: off)")
    step_m: float = Field(default=1.0, gt=0, description="the coarse grid's step (m); smoothed by half of it")
    coarse_cells: int = Field(default=64, ge=8, description="scan cells the coarse grid is scored on")
    candidates: int = Field(default=8, ge=1, description="best distinct grid places refined by pattern search")
    refine_cells: int = Field(default=128, ge=8, description="scan cells the pattern search scores on")


class LookalikeConfig(PlaceSearchConfig):
    """The look-alike check before `localised` is declared (services.mcl.lookalike); hyloc's addition."""

    radius_m: float = Field(
        default=50.0, ge=0,
        description="search the lock's pose shifted by up to this (m) for a place that explains the scan better "
                    "(0: off). Why: on the yard a tight lock on the container row next to the true one scores "
                    "0.06-0.16 below the true row, and nothing else tells them apart. 50 m covers two rows either side "
                    "(42 m): at 40 m locks two rows off were declared (bench/RESULTS.md)")
    margin: float = Field(
        default=0.03, ge=0,
        description="a place wins when its score (fraction of the scan) beats the lock's by more than this. "
                    "hyloc's choice, bench/RESULTS.md: on the yard the true row beat every wrong lock by >= 0.057, "
                    "and no place beat a right lock by more than 0.015")
    lead: float = Field(
        default=0.03, ge=0,
        description="declare only when the lock beats every place within the radius by more than this; a "
                    "place nearly as good (within lead) withholds the declaration until a later check. Why: on "
                    "the yard locks 40-230 m off, beyond a 40 m radius, still had rows around them scoring "
                    "within 0.025 of them, while at the truth the lock leads by a median 0.12 (bench/lookalike.py)")
    recheck_after: int = Field(default=5, ge=1,
                               description="updates an ambiguous candidate waits before it is checked again")
    turned: bool = Field(
        default=True,
        description="also search the lock turned 180° (anywhere within the radius). Why: on the yard a row of "
                    "containers explains a scan about as well driven the other way, so a lock turned 180° 5-10 m "
                    "off was declared (and System 1, whose turned query matches the same rows, agreed with it)")


class ProposalConfig(PlaceSearchConfig):
    """System 1's disagreement acted on only where it proposes a place the scan supports (NdtMcl
    ._system1_competes); hyloc's addition."""

    radius_m: float = Field(
        default=8.0, ge=0,
        description="search within this (m) of each component of the update's prior that System 1 is heard "
                    "through (prior_min_weight) for the place that explains the scan best (0: off, every "
                    "disagreeing update counts, as before). Why: on the campus System 1 sometimes flips between "
                    "the truth and a place 140-190 m off from scan to scan, so the mean of its offsets disagrees "
                    "with a set tight on the truth (19-38σ) and the right mode was dropped; there its far place "
                    "explained 0.2-0.5 less of the scan than the mode (bench/RESULTS.md)")
    margin: float = Field(
        default=0.1, ge=0,
        description="System 1's proposal competes with the mode when its best place away from the mode explains "
                    "at least the mode's score minus this (fractions of the scan, the update's own cells and "
                    "smoothing); only then does a disagreeing update count towards dropping the mode or losing a "
                    "lock")


class MclConfig(ServiceConfig):
    """The NDT-MCL filter (Algorithm 1 of the paper, in the order DESIGN §7 gives)."""

    init: Literal["gp", "fixed", "uniform", "pose"] = Field(default="gp", description="initialisation mode")
    n_sys2: int = Field(default=500, ge=10, description="particles kept after resampling (nominal)")
    n_sys1: int = Field(default=500, ge=0, description="seed particles drawn per update in gp/fixed mode")
    fixed_position_var: list[float] = Field(default=[70.0, 70.0, 3.0], min_length=3, max_length=3,
                                            description="fixed mode: σ² x, y, z (m²), the paper's")
    orientation_var: list[float] = Field(
        default=[0.0225, 0.0225, 0.25], min_length=3, max_length=3,
        description="σ² roll, pitch, yaw (rad²) for gp and fixed seeds (the paper's values; yaw = 0.25)")
    seed_candidates: int = Field(
        default=8, ge=1,
        description="while not localised, draw this many times N_sys1 seed candidates and keep the N_sys1 that "
                    "score best on seed_screen_cells scan cells (1: no screening, the paper's plain draw); "
                    "hyloc's choice, measured by bench/localise.py")
    seed_screen_cells: int = Field(default=32, ge=8,
                                   description="random scan cells the seed candidates are screened on (cheap)")
    pose_position_std: float = Field(default=0.1, ge=0, description="pose mode: initial spread (m)")
    pose_yaw_std: float = Field(default=0.02, ge=0, description="pose mode: initial yaw spread (rad)")
    pose_tilt_std: float = Field(default=0.005, ge=0, description="pose mode: initial roll/pitch spread")
    uniform_grid_step: float = Field(default=0.2, gt=0, description="uniform: grid step and voxel filter (m)")
    uniform_grid_half: int = Field(default=1, ge=0, description="uniform: grid of (2h+1)³ points (h=1: 3×3×3)")
    uniform_yaws: int = Field(default=8, ge=1, description="uniform: evenly spaced yaws per point")
    uniform_decay: float = Field(default=0.6, gt=0, lt=1, description="uniform: particles ×decay per resampling")
    uniform_min_particles: int = Field(default=1000, ge=10, description="uniform: until this many remain")
    neff_gate: float = Field(
        default=0.5, ge=0, le=1,
        description="once localised, resample only when n_eff < neff_gate·N (0: resample every update)")
    mode_radius_m: float = Field(default=1.5, gt=0,
                                 description="the estimate averages the particles this close to the dominant mode")
    mode_keep: bool = Field(
        default=True,
        description="the estimate's mode is the heavier of the mode at the heaviest particle and the mode at the "
                    "last estimate carried by odometry (False: the heaviest particle's, the original rule). Why: "
                    "while converging one fresh seed on a look-alike can be the heaviest particle and the "
                    "published estimate jumps there for an update though its mode holds little weight")
    mode_switch_ratio: float = Field(
        default=2.0, ge=1,
        description="with mode_keep, the estimate leaves the carried mode only for a mode holding more than this "
                    "many times its weight (1: the heavier of the two). Why: while a set converges its modes "
                    "hold 4-33 % each, and the published pose hopped to whichever led by a hair, across the "
                    "0.75 m success radius; at 2 the campus's 1 000 attempts held 94.2 -> 94.8 %, success and "
                    "`localised` unchanged (bench/RESULTS.md, seventeenth session)")
    refine_cells: int = Field(
        default=128, ge=0,
        description="scan cells the estimate's refinement scores on (0: off): the published pose is the pose a "
                    "pattern search reaches from the mode's mean on the exact score (services.mcl.refine), the "
                    "set untouched. Why: while converging the mean sits 0.4-1 m off a right mode for the first "
                    "updates; refined it is mostly within 0.1 m (0.5 ms; bench/RESULTS.md, thirteenth session)")
    refine_moves: int = Field(
        default=1, ge=1,
        description="moves the refinement's pattern search makes per round at most, while they gain "
                    "(services.mcl.refine.pattern_search). Why: one move per round reaches 0.93 m and stops a step "
                    "short of the optimum; on the campus's first 20 updates of 23 attempts the published pose's "
                    "median error fell 0.045 -> 0.037 m and the share over 0.75 m in the first 5 updates 10.4 -> "
                    "4.3 % with 3 moves and 256 cells (bench/RESULTS.md, sixteenth session). 1 by default: with "
                    "3 moves, 256 cells and refine_reach_sigma 3, the campus's 1 000 + 100 attempts held 94.3 % "
                    "against 94.2 %, and one lock 0.8 m off was declared")
    refine_tilt: bool = Field(
        default=False,
        description="the refinement searches roll and pitch too (after each move, a 3x3 pattern about the body "
                    "axes) instead of keeping the mean's. Off: it explains more of the scan (the campus's exact "
                    "score 0.60 -> 0.67) but trades z for tilt on the yard's open ground, where 5 of 100 attempts "
                    "then declared `localised` later or not at all")
    refine_reach_sigma: float | None = Field(
        default=None, gt=0,
        description="publish the refined pose only within this many of the mode's spreads (1σ, largest axis; at "
                    "least the search's first step, 0.5 m) of its mean (None: anywhere the search reaches, 0.93 m "
                    "with one move a round, 2.8 m with three). With more moves a tight wrong set's published pose "
                    "can leave its set for a better place nearby, and the look-alike check's rigid move carries "
                    "the set by that gap (two tiny-world tests; 3 keeps the published pose on its set)")
    refine_held_out: bool = Field(
        default=True,
        description="judge the refinement's gain (refine_min_gain) on the scan cells its search did not score on "
                    "(services.mcl.refine.refine_pose). Why: the search keeps the best of hundreds of poses on its "
                    "cells, so its gain there is biased up; in a yard aisle, where the scan pins the pose only "
                    "across the travel, it published poses 0.4-0.8 m along the aisle for single updates, and a "
                    "lock on the truth was counted falsely `localised` (bench/RESULTS.md, nineteenth session). "
                    "The same outcomes as judging on all cells on the yard's 360 and the campus's 100 runs measured")
    refine_min_gain: float = Field(
        default=0.02, ge=0,
        description="publish the refined pose only when it explains more than this fraction of the scan more "
                    "than the mean (exact score); a converged set's mean is at the optimum to the search's "
                    "finest step (6 cm), where the gains are noise")
    localised_mode_weight: float = Field(default=0.85, gt=0, le=1,
                                         description="localised only if the dominant mode holds this weight")
    localised_after: int = Field(default=3, ge=1, description="... for this many consecutive updates")
    localised_spread_m: float = Field(default=0.75, gt=0,
                                      description="localised when the position spread (1σ, largest axis) < this")
    localised_yaw_deg: float = Field(default=8.0, gt=0, description="... and the yaw spread (1σ) < this")
    localised_min_score: float = Field(
        default=0.5, ge=0, lt=1,
        description="declare `localised` only while the best particle explains at least this fraction "
                    "of the scan (Estimate.score; keeping it: lost_min_score; 0: off); hyloc's "
                    "choice: 2/3 of the median exact score at ground truth on the simulated worlds (0.75; it was "
                    "0.6, and right locks on the campus's streets the map saw in part, scoring 0.55-0.6, were "
                    "dropped; at 0.45 the yard declared a look-alike); "
                    "bench/localise.py prints that map-consistent score to calibrate it on other data")
    localised_prior_sigma: float = Field(
        default=1.75, ge=0,
        description="declare `localised` only while the dominant mode agrees with System 1: the mean of the last "
                    "prior_window priors' x/y offsets from the mode (carried to each prior's scan by odometry), "
                    "whitened by the covariance the seeds are drawn from, is within this many σ (0: off). Why: "
                    "among repeated structure (the yard's container rows, 21 m apart) a wrong but tight cluster "
                    "explains the scan as well as the truth, so no spread or score test can tell them apart; only "
                    "System 1's global information can. A tight mode that stays outside it for lost_patience "
                    "updates is dropped (re-seeded from System 1). hyloc's choice, bench/localise.py: right "
                    "declarations <= 1.3σ, the yard's wrong ones >= 2.3σ")
    prior_keep: bool = Field(
        default=True,
        description="also keep `localised` only while System 1 agrees (beyond localised_prior_sigma for "
                    "lost_patience updates: lost, as a collapsed score). Why: a look-alike can pass the declaring "
                    "test with few priors; System 1's disagreement grows as they accumulate")
    prior_drop_after: int = Field(
        default=10, ge=0,
        description="drop (re-seed) a mode holding >= half the weight that stays beyond localised_prior_sigma "
                    "for this many updates, tight or not (0: only tight ones, after lost_patience). Why: on the "
                    "yard a look-alike row that never gets quite tight held the set for all 140 updates")
    prior_window: int = Field(default=10, ge=5,
                              description="priors (scans) the System 1 agreement averages over (>= core.PRIOR_MIN)")
    prior_offset_clip: float | None = Field(
        default=None, gt=0,
        description="each prior's whitened offset counts in the agreement mean with a norm of at most this many σ "
                    "(None: unclipped). Why: a prior with no component near the pose is one vote against it, not "
                    "forty: on the yard one System 1 seed wholly on a look-alike row (38σ from the truth) moved "
                    "the mean of ten priors from 0.06σ to 5.5σ, and the right mode was dropped")
    prior_min_weight: float = Field(
        default=0.1, ge=0, le=1,
        description="a multimodal prior agrees with a pose through its nearest component among those carrying at "
                    "least this share of its weight (the heaviest always counts; a unimodal prior is its one "
                    "component). Why: on the yard a verified seed's right place weighed 0.7-0.9 while a 0.02-0.05 "
                    "component sat on the look-alike row the set had locked onto, and counted as agreement")
    confirm_sharp: bool = Field(
        default=True,
        description="publish `localised` only once a sharp (exact) score of the tight mode reaches "
                    "localised_min_score; meanwhile the filter tracks as localised but reports `converging`, and "
                    "a candidate that stays under the floor is dropped quietly (re-seeded). Why: the declaring "
                    "test sees the annealed score, which a wrong mode a few metres off passes as well as the "
                    "right one; the exact score, a few updates later, tells them apart")
    lost_min_score: float | None = Field(
        default=0.35, ge=0, lt=1,
        description="the floor to keep `localised` once the lock has shown a sharp score over localised_min_score "
                    "(None: localised_min_score throughout). Lower than the declaring floor: a hysteresis (a "
                    "given pose must prove itself first), so a right lock on a route the map saw only partly "
                    "(the exact score sinks slowly there, to 0.40-0.46 on the small world) is not thrown away; the "
                    "kidnap is the relative fall's (lost_score_ratio) job")
    lost_score_ratio: float = Field(
        default=0.8, gt=0, lt=1,
        description="lost when the best score falls below this fraction of its running value while localised")
    lost_patience: int = Field(default=3, ge=1, description="consecutive collapsed updates that mean lost")
    lost_spread_m: float = Field(default=2.0, gt=0, description="also lost when a localised set spreads past this")
    lost_jump_m: float = Field(default=2.0, gt=0, description="also lost, at once, when the localised mode lies "
                               "more than this from where odometry carries the last update's: the set's weight "
                               "moved to another place (a seed cluster far off outgrew the lock), and that place "
                               "was never declared")
    prior_proposal: ProposalConfig = Field(default_factory=ProposalConfig)
    lookalike: LookalikeConfig = Field(default_factory=LookalikeConfig)
    motion: MotionConfig = Field(default_factory=MotionConfig)
    score: ScoreConfig = Field(default_factory=ScoreConfig)
