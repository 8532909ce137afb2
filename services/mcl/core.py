"""System 2 core: NDT Monte Carlo localisation with System 1 seeds (the paper's Algorithm 1).

No bus, no files, no wall clock in the logic (compute times are measured for diagnostics only).
The caller (the node, the evaluation, tests) feeds one scan at a time:

    mcl = NdtMcl(ndt_map, MclConfig(init="gp"), rng=np.random.default_rng(0))
    est = mcl.update(points_base, stamp_ns, T_odom_base, prior)     # prior: System 1's PosePrior -> Estimate

One update, in the order DESIGN §7 gives:
 1. scan -> NDT cells (ScanVoxeliser at the map's resolution, >= scan_min_points points per cell; a random
    subset of max_scan_cells of them, drawn with the filter's generator);
 2. propagate the previous set by the odometry motion u = T_odom(prev)⁻¹ T_odom(cur) with noise
    (services.mcl.motion; MotionConfig.unlocalised_gain times more noise while not localised, so the set
    explores around partial matches);
 3. draw N_sys1 fresh (seed) particles from this scan's pose prior, without motion: `gp` with the prior's own
    position_cov and orientation_cov, `fixed` around the prior's mean with the paper's fixed covariance
    (σ²x = σ²y = 70, σ²z = 3; orientation σ² 0.0225 roll/pitch, 0.25 yaw); `pose`/`uniform` draw none.
    The very first seeded update (or the first after `lost`) draws N_sys1 + N_sys2. While not localised
    the draw is screened (hyloc's addition): seed_candidates times as many candidates from the same
    distribution, of which the N_sys1 that score best on a random seed_screen_cells of this scan's cells
    (the same smoothed score) are kept: a proposal informed by the scan (cf. Thrun et al. 2001,
    Mixture-MCL). Their prior is corrected so that together they weigh what N_sys1 plain seeds weigh on
    average (see _seed_particles). Why: with these covariances (σz 1.7 m, roll/pitch 8.6°) hardly a raw
    seed is near the truth in all six dimensions at once; the filter found the truth by climbing from
    partial matches, and locked onto wrong ones meanwhile (bench/localise.py: screening about halves the
    updates to localise; it costs ~3 ms per converging update at the defaults, nothing once localised);
 4. weight all by the D2D score (services.mcl.ndt_score): s = the score per scan cell (0..1) and
    log w = log prior + s / τ, τ = ScoreConfig.temperature while not localised, temperature_localised once
    localised (every prior is 1/N after a resampling, so this is Algorithm 1's w = p(o|s));
 5. normalise; the estimate is the weighted mean (position mean, chordal rotation mean) with the weighted
    6x6 covariance over x, y, z, roll, pitch, yaw (deviations in the mean's body frame) of the dominant
    mode: the particles within mode_radius_m of a mean shift started at the heaviest particle (the paper
    averages all particles; fresh seeds spread over tens of metres would drag that mean and spread); then
    the published pose is that mean refined on this scan by a deterministic pattern search on the exact score,
    where that explains noticeably more of the scan, judged on the cells the search did not score on
    (services.mcl.refine, refine_cells, refine_held_out; the set untouched);
 6. resample (low variance) to N_sys2 every update (`uniform`: ×0.6 of the set per update, down to
    uniform_min_particles). Only once localised, resampling is gated on n_eff: when the propagated set
    still has n_eff >= neff_gate·N and no seed scores better than its best particle, it keeps its
    (multiplied) weights, is not resampled, and that update's seeds are dropped.

The score is smoothed by the particles' own pose uncertainty (Pfaff, Burgard, Fox 2006, "Robust Monte-Carlo
localization using adaptive likelihood models"): each D2D covariance sum gets σ_t² + σ_θ²·|u_i|² more on
its diagonal (a rotation error δθ moves a cell at range |u_i| by about |u_i|·δθ). While not localised
σ_t, σ_θ = ScoreConfig.anneal_trans_std, anneal_rot_std: a wider basin of attraction for seeds close but not
exact in all six dimensions (the exact score is sharpest in z, roll and pitch, where the ground plane and
far cells decide). Once localised they shrink to half the set's own spreads (last update's mode, position
and yaw 1σ; half, so that smoothing and spread do not hold each other up), so the score becomes exact as
the set contracts.

Status: `initialising` (no particles yet: waiting for a seed or a pose), `converging`, `localised` (the
dominant mode's position spread, 1σ along its largest axis, < localised_spread_m, its yaw spread <
localised_yaw_deg, it holds >= localised_mode_weight of the weight and the best particle explains at least
localised_min_score of the scan, for localised_after updates in a row; `initialise_pose` starts localised),
`lost` (while localised, for lost_patience updates in a row: the best particle's score fell below
lost_score_ratio × its running value (a sudden fall: kidnap) or below the keeping floor lost_min_score (a
wrong but tight cluster: its own score sets its running value, so the relative test cannot see it, an
absolute floor can); or the mode spread beyond lost_spread_m; or at once, the mode jumped: it lies more than
lost_jump_m from where odometry carries the last update's mode, so the set's weight moved to another place, and
that place was never declared). The running value starts at the first sharp
score after localising (smoothing <= SHARP_SMOOTHING_M; a smoothed one starts it too high and the sharp ones
then look like a fall) and follows the score (×0.9 + 0.1 per update) unless it fell.

What makes `localised` a flag a robot can act on (bench/localise.py on the small and the yard worlds,
bench/RESULTS.md; each an MclConfig option):
- System 1 agreement (localised_prior_sigma, prior_window): the mean of the last priors' x/y offsets from the
  mode, each prior carried to its own scan by odometry and whitened by the covariance seeds are drawn with,
  must lie within localised_prior_sigma σ to declare (and, prior_keep, to keep) `localised`; a mode System 1
  keeps disagreeing with is dropped and re-seeded (prior_drop_after). Among repeated structure (container
  rows 21 m apart) a wrong cluster explains the scan as well as the truth: no score or spread test can tell,
  System 1's global view can, averaged over scans (its per-scan error is large, its mean is not);
  prior_offset_clip (off by default) caps each offset first, so one seed wholly elsewhere is one vote;
- System 1's proposal (prior_proposal): a disagreeing update counts towards dropping the mode (or losing a lock,
  prior_keep) only where System 1 proposes a place the scan supports: near one of the update's heard prior
  components, away from the mode, a place explaining the scan within a margin of the mode's score. A System 1
  that flips between the truth and a far place (the campus's 2012-12-01 stretch: 19-38σ of disagreement with a
  set on the truth) is no evidence against a mode its far place cannot match; declaring still needs agreement;
- confirm_sharp: a tight mode is tracked as localised at once (sharper score) but published only when an exact
  score reaches localised_min_score (the declaring test saw the annealed score, which a mode metres off
  passes too); a candidate that stays below it is dropped quietly (`converging`, re-seeded);
- a lower floor to keep than to declare (lost_min_score): a right lock on a route the map saw only in part
  scores 0.40-0.46 exact, under the declaring floor; the kidnap is the relative fall's job;
- mode_keep: the estimate follows the last estimate's mode carried by odometry unless the heaviest particle's
  mode holds more than mode_switch_ratio (2) times its weight, so one fresh seed on a look-alike does not move
  the published pose for an update, nor does a mode that leads a converging set by a hair;
- the look-alike check (lookalike, services.mcl.lookalike): the update that would declare `localised` first
  searches within 50 m of the lock for a place that explains the same scan better; if one does by more than
  the margin, nothing is declared and the set moves there rigidly (it converges on and is tested again); if
  one comes within `lead` of the lock, the declaration waits for a decisive check on a later scan. The lock
  turned 180° is searched too (a row of containers explains a scan about as well driven the other way). Where
  System 1's errors are as large as the spacing of repeated structure, its vote cannot tell the yard's rows
  apart; the scan can (containers moved, rows end differently), but a tight set only ever scores its own row.
Lost triggers re-seeding: in `gp`/`fixed` the next update starts from its seed alone; `uniform`
re-initialises over the explored positions; `pose` goes on converging from its set (nothing to re-seed
from) until `reset`.

Bad input (issue 11; counted in NdtMcl.counters, the state untouched where rejected):
- a scan stamped the same as the last update's (a duplicate) or at most TIME_JUMP_BACK_S before it (out of
  order) is rejected with StaleScanError: weighing one scan twice would make the set overconfident, and odometry
  cannot carry the set back in time;
- a stamp more than TIME_JUMP_BACK_S before the last one is a time jump backwards (a restarted clock or replay):
  odometry no longer links the set to the present, so the update applies no motion, and System 1's prior window
  is cleared (as after a lost lock); the lost test then finds out if the robot is elsewhere;
- a non-finite or malformed odometry pose is rejected with BadInputError (the set would turn to NaN);
- non-finite points are dropped by the voxeliser and counted;
- an empty scan (no NDT cell: no points, or none finite or in range) is no measurement: the update only
  propagates the set by odometry (no seeds, no weighing, no resampling, status unchanged) and still gives the
  estimate (the lockstep replayer waits for it); a scan that explains nothing must not count as a collapse.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from common.errors import HylocError
from common.geometry import make_transform, matrix_to_euler, matrix_to_quat, quat_to_matrix
from common.ndt_cells import ScanVoxeliser
from common.ndt_map import NdtMap
from services.mcl.config import MclConfig
from services.mcl.lookalike import best_place, lookalike_check
from services.mcl.motion import motion_noise_std, propagate, relative_motion
from services.mcl.ndt_score import ScoreMap, d2d_constants, scan_soa, score_particles
from services.mcl.refine import PATTERN_ROUNDS, refine_pose
from services.mcl.resampling import effective_sample_size, low_variance_resample, normalise_log_weights
from services.mcl.seeding import PosePrior, sample_gaussian, sample_seed, uniform_particles

F64 = NDArray[np.float64]

STATUSES = ("initialising", "converging", "localised", "lost")
#: Phases of `update`, in `Estimate.timings_ms` (compute time, for diagnostics and bench/mcl.py); "lookalike" is the
#: place searches: the look-alike check of a declaration and System 1's proposal (NdtMcl._system1_competes).
PHASES = ("scan_cells", "motion", "seeds", "likelihood", "estimate", "resampling", "lookalike")
#: Once localised, the score counts as sharp (fit to set the lost reference) when its translation smoothing
#: is at most this (m): the set has contracted to a 1σ spread of twice this.
SHARP_SMOOTHING_M = 0.1
#: The System 1 agreement test (MclConfig.localised_prior_sigma) needs at least this many priors: a mean of
#: fewer 10 m-noisy offsets cannot tell a look-alike 20 m away from the truth (measured on the tiny world).
PRIOR_MIN = 5
#: A scan stamped more than this before the last update's is a time jump backwards, not an out-of-order scan (s).
TIME_JUMP_BACK_S = 1.0


class BadInputError(HylocError):
    """An update's input the filter refuses (e.g. a non-finite odometry pose); the filter is left as it was."""


class StaleScanError(BadInputError):
    """A scan not after the last update's (a duplicate, or out of order): refused, the filter left as it was."""


@dataclass
class MclCounters:
    """Bad input seen by one filter (see the module docstring): rejected stale scans and odometry poses, empty
    scans (predict-only updates), non-finite points dropped, time jumps backwards."""

    stale_scans: int = 0
    rejected_odometry: int = 0
    empty_scans: int = 0
    nonfinite_points: int = 0
    time_jumps_back: int = 0


@dataclass(frozen=True, eq=False)
class Estimate:
    """The filter's output for one scan.

    T_map_base (4, 4) and covariance (6, 6) over x, y, z, roll, pitch, yaw are None only while
    `initialising` (no particle yet: there is no estimate, and none is invented). n_particles is the
    set's size at weighting (propagated + seeds); n_eff its effective sample size; score the best
    particle's normalised D2D score (fraction of the scan explained, 0..1); spread_m and yaw_spread_deg
    the dominant mode's 1σ spreads (largest position axis, yaw); mode_weight the share of the weight in
    that mode; n_scan_cells the cells scored; resampled whether the set was resampled;
    timings_ms the compute time per phase (see PHASES); prior_offset_sigma System 1's disagreement with the mode
    (NdtMcl.prior_offset_sigma, σ; nan without priors); sharp whether the score was exact (see status);
    lookalike_margin, on an update that would declare `localised`, how much better (fraction of the scan) the
    best place near the lock explains the scan than the lock (nan: no check; > MclConfig.lookalike.margin: the
    declaration was refused and the set moved there; >= −lookalike.lead: withheld as ambiguous; see
    _check_lookalike); refine_gain how much more of the scan (exact score; on the cells the search left out,
    refine_held_out) the refined pose explains than the mode's mean (nan: refinement off), T_map_base being the
    refined pose when it is > MclConfig.refine_min_gain.
    """

    stamp_ns: int
    status: str
    T_map_base: F64 | None
    covariance: F64 | None
    n_particles: int
    n_eff: float
    score: float
    spread_m: float
    yaw_spread_deg: float
    mode_weight: float
    n_scan_cells: int
    resampled: bool
    n_seeds: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    prior_offset_sigma: float = float("nan")
    sharp: bool = False
    lookalike_margin: float = float("nan")
    refine_gain: float = float("nan")

    @property
    def update_ms(self) -> float:
        return float(sum(self.timings_ms.values()))


def _logsumexp(a: F64) -> float:
    """log Σ exp(a) (stable; np.logaddexp.reduce is ~20x slower on thousands of values)."""
    m = float(np.max(a))
    return m + float(np.log(np.sum(np.exp(a - m))))


def dominant_mode(t: F64, w: F64, radius: float, iters: int = 3, start_xy: F64 | None = None) -> NDArray[np.bool_]:
    """Mask of the particles in the dominant mode: start at the heaviest particle (or at start_xy (2,), m),
    then `iters` times take the particles within `radius` m (horizontal) of the weighted mean of the current
    ones (mean shift). Empty when nothing lies within `radius` of start_xy."""
    c = t[int(np.argmax(w)), :2] if start_xy is None else np.asarray(start_xy, float)
    r2 = radius * radius
    mask = np.sum((t[:, :2] - c) ** 2, axis=1) <= r2
    for _ in range(iters):
        if not mask.any():
            break
        ww = w[mask]
        c = (ww @ t[mask, :2]) / ww.sum()
        new = np.sum((t[:, :2] - c) ** 2, axis=1) <= r2
        if not new.any():
            break
        mask = new
    return mask


def weighted_pose_stats(R: F64, t: F64, w: F64) -> tuple[F64, F64]:
    """Weighted mean pose (4, 4) and 6x6 covariance over x, y, z, roll, pitch, yaw of particles (R, t) with
    normalised weights w. Rotation mean: the chordal L2 mean (Σ w R projected onto SO(3)); orientation
    deviations are the roll, pitch, yaw of R_meanᵀ R_i."""
    mean_t = w @ t
    M = np.einsum("n,nij->ij", w, R)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    mean_R = U @ D @ Vt
    dev = np.empty((len(t), 6))
    dev[:, :3] = t - mean_t
    dev[:, 3:] = matrix_to_euler(np.einsum("ji,njk->nik", mean_R, R))
    cov = (dev * w[:, None]).T @ dev
    return make_transform(mean_R, mean_t), 0.5 * (cov + cov.T)


class PhaseClock:
    """Compute time per phase of an update: `with clock("motion"): ...`; `ms` maps phase -> milliseconds."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[phase] = self.ms.get(phase, 0.0) + 1e3 * (time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class ScanCells:
    """This scan's NDT cells in the score kernel's layout: soa (10, C) f4 (ndt_score.scan_soa), n_cells C,
    smoothing_m the translation smoothing folded into their covariances."""

    soa: NDArray[np.float32]
    n_cells: int
    smoothing_m: float


@dataclass(frozen=True, eq=False)
class SeedParticles:
    """Fresh particles drawn from System 1's prior: R (S, 3, 3), t (S, 3), log_correction (S,) added to their
    log prior (the screening's group correction; zeros for a plain draw)."""

    R: F64
    t: F64
    log_correction: F64

    @staticmethod
    def none() -> SeedParticles:
        return SeedParticles(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0))

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True, eq=False)
class WeighedSet:
    """The weighed particle set of one update: R (N, 3, 3), t (N, 3), normalised weights w (N,), n_eff, the
    best normalised score, how many of the N are this update's seeds, and whether the n_eff gate keeps the
    weights (no resampling)."""

    R: F64
    t: F64
    w: F64
    n_eff: float
    best: float
    n_seeds: int
    keep_weights: bool


@dataclass(frozen=True, eq=False)
class ModeEstimate:
    """The dominant mode: mean pose T_map_base (4, 4), covariance (6, 6) over x, y, z, roll, pitch, yaw, its
    share of the weight, position spread (1σ, largest axis, m) and yaw spread (1σ, degrees)."""

    T_map_base: F64
    covariance: F64
    weight: float
    spread_m: float
    yaw_spread_deg: float


def _nearest_whitened(L_inv: F64, xy: F64, at: F64) -> F64:
    """The whitened offset L_inv[k] · (xy[k] − at) (2,) of the component k (of K) with the smallest norm."""
    z = np.einsum("kij,kj->ki", L_inv, xy - at)
    return z[int(np.argmin(np.einsum("ki,ki->k", z, z)))]


class NdtMcl:
    """The NDT-MCL filter core. Particles are arrays: R (N, 3, 3), t (N, 3) (T_map_base) and log
    weights (N,). `rng` is the only source of randomness (same seed, same inputs -> same outputs)."""

    def __init__(self, ndt_map: NdtMap, cfg: MclConfig, rng: np.random.Generator) -> None:
        self.map = ndt_map
        self.cfg = cfg
        self.rng = rng
        level = ndt_map.fine
        self.score_map = ScoreMap.from_level(level)
        self.d1, self.d2 = d2d_constants(level.resolution, cfg.score.outlier_ratio)
        score_cfg, map_cfg = cfg.score, ndt_map.map_config  # map_config: MapError when the map's is incomplete
        # the scan's cells are regularised as the map's were (same NDT on both sides of the D2D score)
        self.voxeliser = ScanVoxeliser(level.resolution, min_points=score_cfg.scan_min_points,
                                       eig_ratio=map_cfg.eig_ratio, eig_floor=map_cfg.eig_floor,
                                       min_range=score_cfg.scan_min_range, max_range=score_cfg.scan_max_range)
        self.fixed_position_cov = np.diag(cfg.fixed_position_var)
        self.orientation_cov = np.diag(cfg.orientation_var)
        self.updates = 0  # counters survive resets
        self.seedless_updates = 0  # gp/fixed updates that had no seed
        self.lookalike_moves = 0  # declarations a better place nearby refused (the set moved there)
        self.lookalike_deferred = 0  # declarations withheld as ambiguous (a place nearly as good nearby)
        self.counters = MclCounters()
        self._last_stamp_ns: int | None = None  # of the last update: the stream's order, across resets
        self._clear()

    # ------------------------------------------------------------------ state

    def _clear(self) -> None:
        self.R = np.zeros((0, 3, 3))
        self.t = np.zeros((0, 3))
        self.log_w = np.zeros(0)
        self.status = "initialising"
        # tracking: the filter works as localised (sharper score, n_eff gate); published as `localised` once
        # confirmed (at once unless confirm_sharp: then after a sharp score >= localised_min_score)
        self._tracking = False
        # proven: this lock has shown a sharp score >= localised_min_score; only then does the lower keeping
        # floor lost_min_score apply (a hysteresis: in above the upper floor, out below the lower one)
        self._proven = False
        self._last_odom: F64 | None = None
        self._ref_score: float | None = None
        self._collapsed = 0
        self._tight = 0
        self._last_spread = (float("inf"), float("inf"))  # (position m, yaw rad) of the last update's mode
        self._reseed = False
        self._n_target = self.cfg.n_sys2
        self._disagree = 0
        self._lookalike_next = 0  # updates (count) before which a declaration is withheld (an ambiguous check)
        self._last_mode: tuple[F64, F64] | None = None  # (T_map_base, T_odom_base) of the last estimate
        # System 1's recent priors: (T_odom_base (4, 4) at their scan, x/y position (2,) in map, the (2, 2)
        # whitening L⁻¹ of the x/y covariance seeds are drawn with); for the agreement test (prior_offset_sigma)
        self._priors: deque[tuple[F64, F64, F64]] = deque(maxlen=self.cfg.prior_window)

    @property
    def tracking(self) -> bool:
        """Whether the filter works as localised (sharper score, n_eff gate, no screening): `localised`, or a
        candidate on probation (MclConfig.confirm_sharp) that is still reported `converging`."""
        return self._tracking

    @property
    def n_particles(self) -> int:
        return len(self.t)

    def _set(self, R: F64, t: F64) -> None:
        self.R, self.t = R, t
        self.log_w = np.full(len(t), -np.log(max(len(t), 1)))

    def initialise_pose(self, T_map_base: F64) -> None:
        """`pose` mode: N_sys2 particles around a known pose (pose_* spreads of the config). The pose is
        trusted: the filter starts `localised` (tracking; lost detection applies from the next update)."""
        c = self.cfg
        pc = np.diag([c.pose_position_std**2, c.pose_position_std**2, (c.pose_position_std / 4) ** 2])
        oc = np.diag([c.pose_tilt_std**2, c.pose_tilt_std**2, c.pose_yaw_std**2])
        self._set(*sample_gaussian(np.asarray(T_map_base, float), pc, oc, c.n_sys2, self.rng))
        self._n_target = c.n_sys2
        self.status = "localised"
        self._tracking, self._proven = True, False
        self._ref_score = None

    def initialise_uniform(self) -> None:
        """`uniform` mode: the paper's baseline over the map's explored training positions."""
        c = self.cfg
        R, t = uniform_particles(self.map.explored_positions, c.uniform_grid_step, c.uniform_grid_half,
                                 c.uniform_yaws)
        self._set(R, t)
        self._n_target = len(t)
        self.status = "converging"

    def reset(self, prior: PosePrior | None = None) -> None:
        """Global re-initialisation. Without a prior: drop the set (`gp`/`fixed` re-seed from the next
        prior, `uniform` re-initialises over the explored positions, `pose` waits for a pose). With one:
        restart from N_sys1 + N_sys2 particles drawn from it (its own covariances)."""
        self._clear()
        if prior is not None:
            R, t = sample_seed(prior, self.cfg.n_sys1 + self.cfg.n_sys2, self.rng)
            self._set(R, t)
            self.status = "converging"

    # ------------------------------------------------------------------ update (Algorithm 1)

    def update(self, points_base: NDArray[np.floating], stamp_ns: int, T_odom_base: F64,
               prior: PosePrior | None = None) -> Estimate:
        """One filter update for a scan (N, 3) in base_link at stamp_ns, with the odometry pose
        T_odom_base (4, 4) at that stamp and (gp/fixed) System 1's pose prior for this scan or None.
        The phases are Algorithm 1's, in its order (module docstring); each is timed. Bad input (module
        docstring): StaleScanError / BadInputError with the filter untouched; an empty scan predicts only."""
        clock = PhaseClock()
        self._check_input(int(stamp_ns), T_odom_base, points_base)
        localised = self._tracking
        with clock("scan_cells"):
            scan = self._scan_cells(points_base, localised)
        if scan.n_cells == 0:
            return self._predict_only(int(stamp_ns), np.asarray(T_odom_base, float), prior, clock)
        with clock("motion"):
            self._propagate(np.asarray(T_odom_base, float), localised)
        with clock("seeds"):
            seeds = self._draw_seeds(prior, scan, localised)
            self._remember_prior(prior, np.asarray(T_odom_base, float))
        with clock("likelihood"):
            weighed = self._weigh(scan, seeds, localised)
        self.updates += 1
        if weighed is None:
            return Estimate(stamp_ns=int(stamp_ns), status="initialising", T_map_base=None, covariance=None,
                            n_particles=0, n_eff=0.0, score=0.0, spread_m=float("inf"),
                            yaw_spread_deg=float("inf"), mode_weight=0.0, n_scan_cells=scan.n_cells,
                            resampled=False, n_seeds=0, timings_ms=clock.ms)
        with clock("estimate"):
            carried = self._carried_last_mode(np.asarray(T_odom_base, float))
            mode = self._estimate(weighed, np.asarray(T_odom_base, float), carried)
            mode, refine_gain = self._refine(mode, scan)
        with clock("resampling"):
            resampled = self._resample(weighed)
        self._last_spread = (mode.spread_m, float(np.sqrt(max(mode.covariance[5, 5], 0.0))))
        sharp = scan.smoothing_m <= SHARP_SMOOTHING_M
        offset = self.prior_offset_sigma(mode.T_map_base, np.asarray(T_odom_base, float))

        def competes() -> bool:  # asked only where a disagreement would count (a search: not on every update)
            with clock("lookalike"):
                return self._system1_competes(scan, mode, prior, offset)

        before = self.status
        # a lock whose mode is not where odometry carries the last published one: the weight went elsewhere
        jumped = (self._tracking and carried is not None
                  and bool(np.linalg.norm(mode.T_map_base[:3, 3] - carried[:3, 3]) > self.cfg.lost_jump_m))
        self._update_status(mode, weighed.best, sharp=sharp, prior_offset=offset, competes=competes, jumped=jumped)
        margin = float("nan")
        if self.status == "localised" and before != "localised":  # a declaration: it must pass the check
            if self.updates < self._lookalike_next:  # ambiguous at the last check: withheld until the next
                self.status = "converging"
            else:
                with clock("lookalike"):
                    mode, margin = self._check_lookalike(scan, mode, weighed.best, np.asarray(T_odom_base, float))
        if not self._tracking:  # the candidate is gone: the next one is checked at its first declaration
            self._lookalike_next = 0
        return Estimate(stamp_ns=int(stamp_ns), status=self.status, T_map_base=mode.T_map_base,
                        covariance=mode.covariance, n_particles=len(weighed.t), n_eff=weighed.n_eff,
                        score=weighed.best, spread_m=mode.spread_m, yaw_spread_deg=mode.yaw_spread_deg,
                        mode_weight=mode.weight, n_scan_cells=scan.n_cells, resampled=resampled,
                        n_seeds=weighed.n_seeds, timings_ms=clock.ms, prior_offset_sigma=offset, sharp=sharp,
                        lookalike_margin=margin, refine_gain=refine_gain)

    def _system1_competes(self, scan: ScanCells, mode: ModeEstimate, prior: PosePrior | None,
                          offset: float) -> bool:
        """Whether System 1's disagreement with the mode (offset σ, the agreement test's) has a place behind it
        on this scan (MclConfig.prior_proposal): near a component of this update's prior that System 1 is heard
        through, away from the mode, a place that explains the scan at least about as well as the mode. Only
        then does the disagreement count towards dropping the mode or losing a lock: a System 1 that flips to
        a far place the scan does not support is not evidence against a mode the scan does. Always True with
        the check off (radius 0); False without disagreement, without a prior this update or where a heard
        component of this update's prior is itself within localised_prior_sigma of the mode."""
        cfg = self.cfg
        pc = cfg.prior_proposal
        if not (cfg.localised_prior_sigma > 0 and offset > cfg.localised_prior_sigma):
            return False
        if pc.radius_m <= 0:
            return True
        if prior is None:
            return False
        assert prior.positions is not None and prior.quaternions is not None and prior.weights is not None
        T = mode.T_map_base
        _, xy, L_inv = self._priors[-1]  # this update's prior, as _remember_prior kept it
        if np.linalg.norm(_nearest_whitened(L_inv, xy, T[:2, 3])) <= cfg.localised_prior_sigma:
            return False  # this prior itself says the mode: its other places are no case against it
        own = float(self._score(T[None, :3, :3], T[None, :3, 3], scan.soa, scan.n_cells)[0])
        heard = np.flatnonzero(self._heard(prior.weights))
        away_m = self._basin_m(pc.step_m)
        for j in heard[np.argsort(-prior.weights[heard], kind="stable")]:  # the heaviest first: most often decides
            T_c = make_transform(quat_to_matrix(prior.quaternions[j]), prior.positions[j])
            _, s = best_place(self._score, scan.soa, scan.n_cells, T_c, pc, 0.0, T[:2, 3], away_m)
            if s >= own - pc.margin:  # nan (nothing away from the mode) is False
                return True
        return False

    def _check_lookalike(self, scan: ScanCells, mode: ModeEstimate, best: float,
                         T_odom: F64) -> tuple[ModeEstimate, float]:
        """The look-alike check of a declaration (services.mcl.lookalike, MclConfig.lookalike), by the margin m
        = the best place's score − the lock's on this scan:
        - m > margin: a place away from the lock explains the scan better. The lock is not declared; the set
          moves there rigidly (T_place · T_lock⁻¹, its spread kept) and converges on (`converging`, annealed
          score, screened seeds), so its declaration is tested the same way;
        - −lead <= m <= margin: ambiguous (a place nearly as good: repeated structure, where a far look-alike
          lock has look-alikes of its own around it). Not declared yet: the candidate stays on probation and is
          checked again, on another scan, after recheck_after updates;
        - m < −lead: the lock leads every place within the radius: declared.
        Returns this update's mode (moved if so) and m."""
        cfg = self.cfg
        la = cfg.lookalike
        res = lookalike_check(self._score, scan.soa, scan.n_cells, mode.T_map_base, best, la,
                              exclude_m=self._basin_m(la.step_m))
        if res.T_map_base is None or res.margin < -la.lead:
            return mode, res.margin
        if not res.wins(la):
            self.status = "converging"
            self._lookalike_next = self.updates + la.recheck_after
            self.lookalike_deferred += 1
            return mode, res.margin
        assert res.T_map_base is not None
        C = res.T_map_base @ np.linalg.inv(mode.T_map_base)  # map-frame correction
        moved = C @ mode.T_map_base
        self.R = np.einsum("ij,njk->nik", C[:3, :3], self.R)
        self.t = self.t @ C[:3, :3].T + C[:3, 3]
        self.status = "converging"
        self._tracking = self._proven = False
        self._ref_score = None
        self._collapsed = self._tight = 0
        self._last_mode = (moved, T_odom)
        self.lookalike_moves += 1
        return replace(mode, T_map_base=moved), res.margin

    def _check_input(self, stamp_ns: int, T_odom_base: F64, points_base: NDArray[np.floating]) -> None:
        """Refuse a stale scan or a bad odometry pose before anything changes; note a time jump backwards
        (no motion this update, System 1's window cleared) and count non-finite points."""
        T = np.asarray(T_odom_base)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            self.counters.rejected_odometry += 1
            raise BadInputError(f"scan {stamp_ns}: expected a finite (4, 4) odometry pose T_odom_base, found "
                                f"shape {T.shape}{' with NaN/inf' if T.shape == (4, 4) else ''}; scan refused")
        last = self._last_stamp_ns
        if last is not None and stamp_ns < last - int(TIME_JUMP_BACK_S * 1e9):
            self.counters.time_jumps_back += 1
            self._last_odom = None  # odometry of another timeline: no motion from it
            self._priors.clear()
            self._last_mode = None
        elif last is not None and stamp_ns <= last:
            self.counters.stale_scans += 1
            raise StaleScanError(f"scan {stamp_ns}: {'duplicate' if stamp_ns == last else 'out of order'}, not "
                                 f"after the last update's {last} (expected a later stamp; refused)")
        self._last_stamp_ns = stamp_ns
        pts = np.asarray(points_base)
        if pts.ndim == 2 and pts.dtype.kind == "f":
            self.counters.nonfinite_points += int(len(pts) - np.count_nonzero(np.isfinite(pts).all(axis=1)))

    def _predict_only(self, stamp_ns: int, T_odom: F64, prior: PosePrior | None, clock: PhaseClock) -> Estimate:
        """An empty scan: propagate the set by odometry and give its estimate with its weights as they are
        (no seeds, no weighing, no resampling, status unchanged; module docstring)."""
        self.counters.empty_scans += 1
        self.updates += 1
        with clock("motion"):
            self._propagate(T_odom, self._tracking)
        self._remember_prior(prior, T_odom)  # System 1 still saw the BEV window
        if self.n_particles == 0:
            return Estimate(stamp_ns=stamp_ns, status="initialising", T_map_base=None, covariance=None,
                            n_particles=0, n_eff=0.0, score=0.0, spread_m=float("inf"),
                            yaw_spread_deg=float("inf"), mode_weight=0.0, n_scan_cells=0, resampled=False,
                            n_seeds=0, timings_ms=clock.ms)
        w = normalise_log_weights(self.log_w)
        held = WeighedSet(self.R, self.t, w, effective_sample_size(w), 0.0, 0, keep_weights=True)
        with clock("estimate"):
            mode = self._estimate(held, T_odom, self._carried_last_mode(T_odom))
        self._last_spread = (mode.spread_m, float(np.sqrt(max(mode.covariance[5, 5], 0.0))))
        return Estimate(stamp_ns=stamp_ns, status=self.status, T_map_base=mode.T_map_base,
                        covariance=mode.covariance, n_particles=self.n_particles, n_eff=held.n_eff, score=0.0,
                        spread_m=mode.spread_m, yaw_spread_deg=mode.yaw_spread_deg, mode_weight=mode.weight,
                        n_scan_cells=0, resampled=False, n_seeds=0, timings_ms=clock.ms,
                        prior_offset_sigma=self.prior_offset_sigma(mode.T_map_base, T_odom))

    def _remember_prior(self, prior: PosePrior | None, T_odom: F64) -> None:
        """Keep this scan's prior (gp/fixed) for the System 1 agreement test, with the odometry pose at its
        scan and the whitening of the x/y covariance the seeds are drawn from (fixed: the fixed one)."""
        if prior is None or self.cfg.init not in ("gp", "fixed"):
            return
        assert prior.positions is not None and prior.position_covs is not None
        covs = (np.broadcast_to(self.fixed_position_cov, prior.position_covs.shape) if self.cfg.init == "fixed"
                else prior.position_covs)  # (K, 3, 3): one per component (K = 1 unimodal)
        assert prior.weights is not None
        heard = self._heard(prior.weights)
        c2 = 0.5 * (covs[heard, :2, :2] + covs[heard, :2, :2].mT) + 1e-6 * np.eye(2)  # degenerate: invertible
        self._priors.append((T_odom, prior.positions[heard, :2].copy(), np.linalg.inv(np.linalg.cholesky(c2))))

    def _heard(self, weights: F64) -> NDArray[np.bool_]:
        """The components (K,) of a prior System 1 is heard through: at least prior_min_weight of its weight
        (the heaviest always)."""
        return weights >= min(self.cfg.prior_min_weight, float(weights.max()))

    def _basin_m(self, step_m: float) -> float:
        """How far (m) from the mode a place searched on a grid of step_m lies outside the mode's own basin."""
        return max(self.cfg.mode_radius_m, 2.0 * step_m)

    def prior_offset_sigma(self, T_map_base: F64, T_odom_base: F64) -> float:
        """System 1's disagreement with a pose T_map_base (4, 4) at odometry pose T_odom_base (4, 4): the norm
        (σ) of the mean whitened x/y offset of the last prior_window priors from that pose carried back to
        each prior's scan by odometry (T_map_base · T_odom_base⁻¹ · T_odom_j). The mean, not each offset:
        System 1's errors are large per scan but centred on the truth, a look-alike's offset is not. nan
        with fewer than PRIOR_MIN priors (no evidence)."""
        if len(self._priors) < PRIOR_MIN:
            return float("nan")
        T_odom_j = np.stack([p[0] for p in self._priors])
        T_map_odom = T_map_base @ np.linalg.inv(T_odom_base)
        implied = T_odom_j[:, :3, 3] @ T_map_odom[:3, :3].T + T_map_odom[:3, 3]
        # each prior's offset from its component nearest the pose (whitened): a multimodal System 1 agrees
        # with a place when one of its components keeps saying it (unimodal: the one component)
        z = np.stack([_nearest_whitened(L_inv, xy, implied[j, :2])
                      for j, (_, xy, L_inv) in enumerate(self._priors)])
        clip = self.cfg.prior_offset_clip
        if clip is not None:  # a far prior is one vote against, not a weight that outvotes the rest
            norm = np.linalg.norm(z, axis=1, keepdims=True)
            z = z * np.minimum(1.0, clip / np.maximum(norm, 1e-12))
        return float(np.linalg.norm(z.mean(axis=0)))

    def _scan_cells(self, points_base: NDArray[np.floating], localised: bool) -> ScanCells:
        """1. The scan's NDT cells in the kernel's layout, smoothed by the particles' pose uncertainty: the
        annealing stds while not localised, once localised half the set's own spreads (last update) down to
        the exact score."""
        cells = self.voxeliser.cells(points_base, self.rng, self.cfg.score.max_scan_cells)
        st, sr = self.cfg.score.anneal_trans_std, self.cfg.score.anneal_rot_std
        if localised:
            st, sr = min(st, 0.5 * self._last_spread[0]), min(sr, 0.5 * self._last_spread[1])
        return ScanCells(scan_soa(cells.means, cells.covs, st, sr), len(cells), st)

    def _propagate(self, T_odom: F64, localised: bool) -> None:
        """2. Move the previous set by the odometry since the last scan (after a `lost`: drop it first, or
        re-initialise `uniform`). More noise while not localised, so the set explores around partial
        matches."""
        cfg = self.cfg
        if self._reseed:
            if cfg.init in ("gp", "fixed"):
                self.R, self.t, self.log_w = np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0)
            elif cfg.init == "uniform":
                self.initialise_uniform()
            self._reseed = False
        if cfg.init == "uniform" and self.n_particles == 0:
            self.initialise_uniform()
        if self.n_particles and self._last_odom is not None:
            u = relative_motion(self._last_odom, T_odom)
            gain = 1.0 if localised else cfg.motion.unlocalised_gain
            self.R, self.t = propagate(self.R, self.t, u, motion_noise_std(u, cfg.motion, gain), self.rng)
        self._last_odom = T_odom

    def _draw_seeds(self, prior: PosePrior | None, scan: ScanCells, localised: bool) -> SeedParticles:
        """3. N_sys1 fresh particles from this scan's prior, without motion (`gp`: its covariances, `fixed`:
        the fixed ones; N_sys1 + N_sys2 when the set is empty). While not localised the draw is screened
        (module docstring, step 3): seed_candidates times as many candidates, the best on a random
        seed_screen_cells of the scan cells kept, with the group correction of their log prior."""
        cfg = self.cfg
        if cfg.init not in ("gp", "fixed"):
            return SeedParticles.none()
        if prior is None:
            self.seedless_updates += 1
            return SeedParticles.none()
        n = cfg.n_sys1 if self.n_particles else cfg.n_sys1 + cfg.n_sys2
        pc = self.fixed_position_cov if cfg.init == "fixed" else None
        oc = self.orientation_cov if cfg.init == "fixed" else None
        k = cfg.seed_candidates
        if localised or k <= 1 or n == 0 or scan.n_cells == 0:
            R, t = sample_seed(prior, n, self.rng, pc, oc)
            return SeedParticles(R, t, np.zeros(n))
        R, t = sample_seed(prior, k * n, self.rng, pc, oc)
        m = min(cfg.seed_screen_cells, scan.n_cells)
        subset = np.ascontiguousarray(scan.soa[:, np.sort(self.rng.choice(scan.n_cells, m, replace=False))])
        a = self._score(R, t, subset, m) / cfg.score.temperature  # screen log-likelihoods
        keep = np.sort(np.argpartition(-a, n - 1)[:n])
        # Group correction: the kept seeds together carry the likelihood mass that n plain seeds carry on
        # average (n · mean of the candidates' screen likelihoods), not the mass of the best 1/k of them;
        # among themselves they keep their full-score weights. Without it, screened seeds outweigh a
        # converged set every update (a `gp` set with tight seeds never settled into `localised`).
        corr = np.log(n) + _logsumexp(a) - np.log(len(a)) - _logsumexp(a[keep])
        return SeedParticles(R[keep], t[keep], np.full(n, corr))

    def _score(self, R: F64, t: F64, soa: NDArray[np.float32], n_cells: int) -> F64:
        """Normalised D2D score (0..1, the fraction of the scan explained) of each particle (R, t)."""
        s = score_particles(R, t, soa, self.score_map, self.d1, self.d2, threads=self.cfg.score.threads)
        return s / (-self.d1 * max(n_cells, 1))

    def _weigh(self, scan: ScanCells, seeds: SeedParticles, localised: bool) -> WeighedSet | None:
        """4.-5. Weigh the propagated set and the seeds by the scan and normalise: log w = log prior + s / τ.
        Once localised the n_eff gate may keep the propagated set's weights (and drop this update's seeds).
        None when there is no particle at all (`initialising`)."""
        cfg = self.cfg
        n_prop = self.n_particles
        log_prior = self.log_w - np.logaddexp.reduce(self.log_w) if n_prop else self.log_w
        lik_prop = self._score(self.R, self.t, scan.soa, scan.n_cells) if n_prop else np.zeros(0)
        lik_seed = self._score(seeds.R, seeds.t, scan.soa, scan.n_cells) if len(seeds) else np.zeros(0)
        tau = cfg.score.temperature_localised if localised else cfg.score.temperature
        keep_weights = False
        if localised and cfg.neff_gate > 0 and n_prop > 0:
            # keep the propagated set and its weights unless they degenerate or a seed explains the scan
            # better than every particle of the set (then Algorithm 1 resumes)
            w_prop = normalise_log_weights(log_prior + lik_prop / tau)
            seed_better = len(lik_seed) > 0 and lik_seed.max() > lik_prop.max()
            keep_weights = effective_sample_size(w_prop) >= cfg.neff_gate * n_prop and not seed_better
            if keep_weights:
                seeds, lik_seed = SeedParticles.none(), lik_seed[:0]
        if n_prop + len(seeds) == 0:
            return None
        if len(seeds):
            # seeds enter with the average prior weight of a propagated particle (1/N after resampling),
            # plus the group correction of screened seeds
            seed_prior = seeds.log_correction + (-np.log(n_prop) if n_prop else 0.0)
            R = np.concatenate([self.R, seeds.R])
            t = np.concatenate([self.t, seeds.t])
            log_prior = np.concatenate([log_prior, seed_prior])
        else:
            R, t = self.R, self.t
        lik = np.concatenate([lik_prop, lik_seed])
        # after a resampling every prior is 1/N and the weights are this scan's likelihoods (Algorithm 1's
        # w = p(o|s)); a gated set carries its weights on
        w = normalise_log_weights(log_prior + lik / tau)
        return WeighedSet(R, t, w, effective_sample_size(w), float(lik.max()), len(seeds), keep_weights)

    def _carried_last_mode(self, T_odom: F64) -> F64 | None:
        """The last published estimate (4, 4) carried by odometry to T_odom (4, 4): T_last · odom_last⁻¹ · T_odom;
        None without one (none yet, or a time jump backwards cleared it)."""
        if self._last_mode is None:
            return None
        T_last, odom_last = self._last_mode
        return np.asarray(T_last @ np.linalg.inv(odom_last) @ T_odom)

    def _estimate(self, s: WeighedSet, T_odom: F64, carried: F64 | None) -> ModeEstimate:
        """5. The estimate: weighted mean and 6x6 covariance of the dominant mode (mode_keep: the mode at
        `carried`, the last estimate carried by odometry, unless the mode at the heaviest particle holds more than
        mode_switch_ratio times its weight)."""
        mode = dominant_mode(s.t, s.w, self.cfg.mode_radius_m)
        weight = float(s.w[mode].sum())
        if self.cfg.mode_keep and carried is not None:
            kept = dominant_mode(s.t, s.w, self.cfg.mode_radius_m, start_xy=carried[:2, 3])
            kept_weight = float(s.w[kept].sum())
            if kept_weight * self.cfg.mode_switch_ratio > weight:
                mode, weight = kept, kept_weight
        T, cov = weighted_pose_stats(s.R[mode], s.t[mode], s.w[mode] / weight)
        self._last_mode = (T, T_odom)
        spread = float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3])[-1], 0.0)))
        return ModeEstimate(T, cov, weight, spread, float(np.degrees(np.sqrt(max(cov[5, 5], 0.0)))))

    def _refine(self, mode: ModeEstimate, scan: ScanCells) -> tuple[ModeEstimate, float]:
        """5b. The mode's mean refined on this scan (services.mcl.refine), kept when it explains more than
        refine_min_gain of the scan more and stays within refine_reach_sigma spreads of the mean; the set
        untouched. Returns the mode (moved if so) and the gain."""
        cfg = self.cfg
        if cfg.refine_cells == 0:
            return mode, float("nan")
        T, gain = refine_pose(self._score, scan.soa, scan.n_cells, mode.T_map_base, cfg.refine_cells,
                              cfg.refine_moves, cfg.refine_tilt, cfg.refine_held_out)
        reach = np.inf if cfg.refine_reach_sigma is None else max(PATTERN_ROUNDS[0][0],
                                                                    cfg.refine_reach_sigma * mode.spread_m)
        if not gain > cfg.refine_min_gain or np.linalg.norm(T[:3, 3] - mode.T_map_base[:3, 3]) > reach:
            return mode, gain
        assert self._last_mode is not None  # _estimate set it
        self._last_mode = (T, self._last_mode[1])  # mode_keep carries the published pose
        return replace(mode, T_map_base=T), gain

    def _resample(self, s: WeighedSet) -> bool:
        """6. Low-variance resampling to N_sys2 (`uniform`: the paper's ×0.6 schedule down to
        uniform_min_particles), unless the n_eff gate kept the weights. Returns whether it resampled."""
        cfg = self.cfg
        if s.keep_weights:
            self.R, self.t, self.log_w = s.R, s.t, np.log(np.maximum(s.w, 1e-300))
            return False
        if cfg.init == "uniform":
            self._n_target = max(cfg.uniform_min_particles, int(cfg.uniform_decay * self._n_target))
            m = self._n_target
        else:
            m = cfg.n_sys2
        idx = low_variance_resample(s.w, m, self.rng)
        self._set(s.R[idx], s.t[idx])
        return True

    def _update_status(self, mode: ModeEstimate, best: float, sharp: bool, prior_offset: float,
                       competes: Callable[[], bool], jumped: bool = False) -> None:
        """`localised` / `lost` / `converging` from this update's dominant mode, best score and System 1's
        disagreement with the mode (σ, nan: no evidence), which counts against the mode only where System 1
        proposes a place the scan supports (competes(), _system1_competes), and whether the mode jumped away
        from the lock (lost_jump_m) (module docstring, Status)."""
        cfg = self.cfg
        keep_floor = cfg.localised_min_score if cfg.lost_min_score is None else cfg.lost_min_score
        spread, mode_weight = mode.spread_m, mode.weight
        # The absolute floor (localised_min_score): a wrong but tight cluster sets its own running reference
        # (lost_score_ratio is relative), so only a floor that does not move with the cluster finds it out.
        # While converging `best` is the annealed score (higher than the exact one: a lenient check).
        if self._tracking:
            confirmed = self.status == "localised"
            if self._ref_score is None and sharp:  # the first sharp score since localising: the reference
                self._ref_score = best  # (a smoothed one would set it too high, and the sharp ones "collapse")
            ref = self._ref_score
            dropped = ref is not None and best < cfg.lost_score_ratio * ref  # a sudden fall (kidnap)
            # a lock keeps the lower floor only once proven (a sharp score over the declaring floor): a candidate
            # on probation, or a given pose (initialise_pose) that never scored that well, keeps the upper one
            collapsed = dropped or best < (keep_floor if self._proven else cfg.localised_min_score)
            self._proven = self._proven or (sharp and best >= cfg.localised_min_score)
            # System 1 disagrees with the lock (prior_keep): a look-alike that passed the declaring test
            collapsed = collapsed or (cfg.prior_keep and competes())
            if ref is not None and not dropped:
                self._ref_score = 0.9 * ref + 0.1 * best
            self._collapsed = self._collapsed + 1 if collapsed else 0
            if jumped or self._collapsed >= cfg.lost_patience or spread > cfg.lost_spread_m:
                # a candidate never published is rejected quietly (`converging`): there was no lock to lose
                self.status = "lost" if confirmed else "converging"
                self._tracking = self._proven = False
                if confirmed:  # a lock lost (a kidnap): odometry no longer links the past priors to the present
                    self._priors.clear()
                self._reseed = cfg.init != "pose"
                self._ref_score = None
                self._collapsed = 0
            elif not confirmed and sharp and best >= cfg.localised_min_score:
                self.status = "localised"
            return
        shape = self._tight_shape(mode, best)
        # gp/fixed (the modes with System 1): without evidence (too few priors, nan) nothing is declared (the
        # comparison is False for nan); `pose` and `uniform` have no System 1 to agree with
        gated = cfg.localised_prior_sigma > 0 and cfg.init in ("gp", "fixed")
        disagrees = gated and not prior_offset <= cfg.localised_prior_sigma
        tight = shape and not disagrees  # tight but System 1 disagrees (a look-alike): not declared
        # a mode System 1 persistently disagrees with is dropped (re-seeded): tight, after lost_patience
        # updates; any mode holding half the weight, after prior_drop_after (0: off). Only on evidence: nan
        # (fewer than PRIOR_MIN priors) declares nothing but drops nothing either (it used to drop a set tight
        # on the truth after its first lost_patience updates, before System 1 could have agreed)
        against = gated and prior_offset > cfg.localised_prior_sigma
        heavy = cfg.prior_drop_after > 0 and mode_weight >= 0.5
        if not (against and (shape or heavy)):
            self._disagree = 0
        elif competes():  # a disagreement without a competing place (prior_proposal) neither counts nor resets
            self._disagree += 1
        patience = cfg.lost_patience if shape else cfg.prior_drop_after
        if self._disagree >= patience > 0:
            self._reseed = cfg.init in ("gp", "fixed")
            self._disagree = 0
        self._tight = self._tight + 1 if tight else 0
        if self._tight >= cfg.localised_after:
            self._tracking, self._proven = True, False
            self.status = "converging" if cfg.confirm_sharp else "localised"
            self._ref_score = None  # this update's score was annealed; the first sharp one sets the reference
            self._collapsed = 0
            self._tight = 0
        else:
            self.status = "converging"

    def _tight_shape(self, mode: ModeEstimate, best: float) -> bool:
        """The declaring test without System 1: spread, yaw spread, mode weight and (annealed) score."""
        cfg = self.cfg
        return (mode.spread_m < cfg.localised_spread_m and mode.yaw_spread_deg < cfg.localised_yaw_deg
                and mode.weight >= cfg.localised_mode_weight and best >= cfg.localised_min_score)

    # ------------------------------------------------------------------ views

    def particles(self, max_count: int | None = None) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Poses (M, 7) f4 as x, y, z, qx, qy, qz, qw and normalised weights (M,) f4 of the current set,
        evenly decimated to at most max_count (for viewing: ParticleSet)."""
        n = self.n_particles
        idx = np.arange(n) if max_count is None or n <= max_count else np.linspace(0, n - 1, max_count).astype(int)
        w = normalise_log_weights(self.log_w[idx]) if n else np.zeros(0)
        poses = np.concatenate([self.t[idx], matrix_to_quat(self.R[idx])], axis=1) if n else np.zeros((0, 7))
        return poses.astype(np.float32), w.astype(np.float32)
