"""One localisation attempt of the Table II protocol (DESIGN §7 evaluate), in process. Pure: the scans come
from an injected `Frames` source, randomness from the attempt's seed, CPU time from an injected clock
(time.thread_time: CPU of this thread, so the figure does not depend on how many workers share the machine).

An attempt = (session, start frame, method, seed[, kidnap]):
- warm-up (untimed): the k−1 scans before the start go into the BEV window ("the BEV window before the start
  is available"); only `gp` and `fixed` render BEVs (Scan Context reads the single scan, `uniform` no seed);
- then up to max_updates updates, each timed as one block: BEV + seed + NdtMcl.update, where the seed is
  System 1's prediction on the BEV (`gp`: its own covariance; `fixed`: its mean, the filter's fixed
  covariance), Scan Context's retrieved pose (`sc`: as a `fixed`-mode mean) or nothing (`uniform`);
- per update: the 3D position error of the published estimate (inf while `initialising`: there is none),
  the status, the CPU seconds. When the first success comes in the last HELD_UPDATES updates the attempt runs
  on until the held check can be made (the plan leaves room for it).

A kidnap is played by the replayer's own plan (services/replayer/kidnap.py play_sequence, DESIGN §6), so an
attempt sees exactly what `hyloc replay nclt --kidnap` publishes: after `kidnap.after` updates the scans
continue from frame `kidnap.to_frame` of the same session, the stamps shifted so the step across the jump is
the normal scan period, the odometry re-based so across the jump it moves by the step the robot would have
driven and afterwards exactly as the source: nothing but the scans tells the filter.

`outcome` turns the per-update rows into the attempt's figures (success, held, time, `localised`, false
`localised`, tracking error, kidnap detection and re-localisation).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from common.errors import HylocError
from common.ndt_map import NdtMap
from services.bev.config import BevConfig
from services.bev.core import BevAccumulator
from services.gp.serve import SeedFields, SeedPredictor
from services.mcl.config import MclConfig
from services.mcl.core import Estimate, NdtMcl
from services.mcl.seeding import PosePrior
from services.replayer.kidnap import Jump, PlayedSequence, play_sequence

F64 = NDArray[np.float64]

#: DESIGN §7: success is a 3D position error under this (m)
SUCCESS_M = 0.75
#: ... and "held" when it stays under it for this many more updates
HELD_UPDATES = 10
METHODS = ("gp", "fixed", "uniform", "sc", "gp_multi", "fixed_multi")
#: the filter mode each method runs (`sc` is the filter in `fixed` mode seeded by Scan Context; the `_multi`
#: methods are gp and fixed with System 1's multimodal seeds, issue 12)
FILTER_MODE = {"gp": "gp", "fixed": "fixed", "uniform": "uniform", "sc": "fixed", "gp_multi": "gp",
               "fixed_multi": "fixed"}
#: the methods that read System 1 (a model, BEVs)
SYSTEM1_METHODS = ("gp", "fixed", "gp_multi", "fixed_multi")


class AttemptError(HylocError):
    """An attempt that cannot be run as asked (frames outside the session, a method without its system)."""


class Frames(Protocol):
    """One session's scans: stamps_ns (K,) int64, T_map_base and T_odom_base (K, 4, 4) at the scan stamps,
    and the points (N, 3) f4 in base_link of scan i."""

    date: str
    stamps_ns: NDArray[np.int64]
    T_map_base: F64
    T_odom_base: F64

    def points(self, i: int) -> NDArray[np.float32]: ...


class Retriever(Protocol):
    """A place recogniser (bench/scancontext.py ScanContextDb): scan (N, 3) in base_link -> an object whose
    T_map_base (4, 4) is the retrieved pose."""

    def query(self, points_base: NDArray[np.float32]) -> Any: ...


@dataclass(frozen=True)
class Kidnap:
    """After `after` updates the scans jump to frame `to_frame` of the same session."""

    after: int
    to_frame: int


@dataclass(frozen=True)
class AttemptSpec:
    """index: the attempt's number in the plan (the same for every method); start: the session frame of the
    first timed update; seed: entropy of the filter's generator (base seed, attempt index)."""

    index: int
    session: str
    start: int
    method: str
    seed: tuple[int, ...]
    kidnap: Kidnap | None = None


def mcl_seed(seed: tuple[int, ...]) -> int:
    """The integer N for which `hyloc mcl --seed N` (numpy.random.default_rng(N)) gives the attempt's filter
    generator (default_rng(SeedSequence(seed))), so an attempt can be replayed through the processes:
    SeedSequence reads an int as its little-endian 32-bit words, so (a, b) and a + b·2³² are the same entropy
    (and a trailing 0 word, e.g. attempt 0, is no entropy: the pool pads with zeros). AttemptError for a
    word outside 0 .. 2³² − 1 or more words than the pool holds (4)."""
    if not 1 <= len(seed) <= 4 or any(not 0 <= int(w) < 2**32 for w in seed):
        raise AttemptError(f"attempt seed {seed}: expected 1 to 4 words in 0..2**32-1 to pass as hyloc mcl --seed")
    return sum(int(w) << (32 * i) for i, w in enumerate(seed))


def played_scans(frames: Frames, first: int, n: int, kidnap_before: int | None = None,
                 kidnap_to: int | None = None, what: str = "an attempt") -> tuple[NDArray[np.int64], PlayedSequence]:
    """The n scans an attempt plays from session frame `first`, as the replayer's plan (kidnap.play_sequence):
    without a kidnap frames first, first+1, ...; with one, up to frame `kidnap_before` (the last scan before
    the jump), then kidnap_to, kidnap_to+1, ... Returns (the session frame of each scan played (n,), the plan:
    its stamp_ns (n,), re-based T_odom_base and true T_map_base (n, 4, 4) in play order).

    The plan is made on the attempt's window of the session (the scans played plus the one the jump replaces,
    whose odometry step carries across the jump): forward jumps give exactly the whole session's plan there;
    a backward jump (which the evaluation's plan may draw, `--kidnap` may not) gets the same re-basing.
    AttemptError naming `what` for frames outside the session."""
    if kidnap_before is None or kidnap_to is None or kidnap_before - first + 1 >= n:  # (no jump within the n)
        src = np.arange(first, first + n, dtype=np.int64)
        jumps: tuple[Jump, ...] = ()
    else:
        k = kidnap_before - first + 1  # scans played before the jump
        src = np.concatenate([np.arange(first, kidnap_before + 2, dtype=np.int64),
                              np.arange(kidnap_to, kidnap_to + n - k, dtype=np.int64)])
        jumps = (Jump(k - 1, k + 1),)
    if len(src) and (src.min() < 0 or src.max() >= len(frames.stamps_ns)):
        raise AttemptError(f"{what}: session {frames.date} has {len(frames.stamps_ns)} frames, the attempt needs "
                           f"frames {int(src.min())}..{int(src.max())}")
    plan = play_sequence(frames.stamps_ns[src], frames.T_odom_base[src], frames.T_map_base[src], jumps)
    return src[plan.scan_index], plan


@dataclass(frozen=True, eq=False)
class AttemptRows:
    """Per update of an attempt: error_m (n,) 3D position error (inf: no estimate), status (n,), cpu_s (n,)
    CPU seconds of BEV + seed + MCL, frame (n,) the session frame; max_updates the protocol's budget (rows
    past it only serve the held check)."""

    spec: AttemptSpec
    error_m: F64
    status: tuple[str, ...]
    cpu_s: F64
    frame: NDArray[np.int64]
    max_updates: int


def prior_of(f: SeedFields) -> PosePrior:
    """System 2's PosePrior of a System 1 seed, every component of it (one for a unimodal seed)."""
    if not f.components:
        return PosePrior(f.position, f.position_cov, f.quaternion, f.orientation_cov, f.source_stamp_ns)
    return PosePrior.of_components(f.components, f.source_stamp_ns, f.orientation_cov)


@dataclass(frozen=True)
class UpdateView:
    """One update of an attempt as an observer sees it: its number n (0 = the first), the session frame, the
    filter's estimate, this scan's System 1 / Scan Context prior (None: none), the filter itself (its set after
    the update) and the ground truth T_map_base (4, 4)."""

    n: int
    frame: int
    estimate: Estimate
    prior: PosePrior | None
    filter: NdtMcl
    truth: F64


class AttemptRunner:
    """The systems of one worker, loaded once, and `run(spec, frames, max_updates)` for each attempt.

    predictor (System 1) and its BEV config are needed by `gp` and `fixed`, multi_predictor (System 1 with its
    place bank, multimodal) by `gp_multi` and `fixed_multi`, retriever by `sc`. filter_cfg is
    the filter's config; its `init` is set per method (FILTER_MODE). clock: CPU seconds (time.thread_time).
    """

    def __init__(self, ndt_map: NdtMap, filter_cfg: MclConfig, predictor: SeedPredictor | None = None,
                 bev_cfg: BevConfig | None = None, retriever: Retriever | None = None,
                 clock: Callable[[], float] = time.thread_time, multi_predictor: SeedPredictor | None = None) -> None:
        self.map, self.filter_cfg = ndt_map, filter_cfg
        self.predictor, self.bev_cfg, self.retriever, self.clock = predictor, bev_cfg, retriever, clock
        self.multi_predictor = multi_predictor
        self.fixed_position_cov = np.diag(filter_cfg.fixed_position_var)
        self.orientation_cov = np.diag(filter_cfg.orientation_var)

    @property
    def warmup_scans(self) -> int:
        """Scans before the start fed to the BEV window (k−1)."""
        return 0 if self.bev_cfg is None else self.bev_cfg.k - 1

    def frames_needed(self, max_updates: int) -> int:
        """Frames an attempt may read from its start (or from a kidnap's to_frame): the updates + the held check."""
        return max_updates + HELD_UPDATES

    def warm_up(self, frames: Frames, start: int) -> None:
        """One throwaway update per seeded method this runner can run, from frame `start`: the first call of
        a numba kernel or of torch in a process costs far more CPU than the later ones (loading, allocating),
        which the first attempt of each worker would otherwise be charged with."""
        methods = ((["gp"] if self.predictor is not None else []) + (["sc"] if self.retriever is not None else [])
                   + (["gp_multi"] if self.multi_predictor is not None else []))
        for m in methods:  # (uniform alone: its kernels are the same, and its attempts last minutes)
            self.run(AttemptSpec(-1, "warm-up", start, m, (0,)), frames, 1)

    def run(self, spec: AttemptSpec, frames: Frames, max_updates: int,
            observe: Callable[[UpdateView], None] | None = None) -> AttemptRows:
        """The attempt's rows; `observe`, when given, sees every update as it happens (bench/trace_attempt.py)."""
        if spec.method not in METHODS:
            raise AttemptError(f"attempt {spec.index}: method {spec.method!r} is not one of {', '.join(METHODS)}")
        uses_bev = spec.method in SYSTEM1_METHODS
        if uses_bev and (self.predictor is None or self.bev_cfg is None):
            raise AttemptError(f"attempt {spec.index}: method {spec.method} needs System 1 (a model), none loaded")
        if spec.method.endswith("_multi") and self.multi_predictor is None:
            raise AttemptError(f"attempt {spec.index}: method {spec.method} needs System 1's place bank, none loaded")
        if spec.method == "sc" and self.retriever is None:
            raise AttemptError(f"attempt {spec.index}: method sc needs the Scan Context database, none built")
        n_total = self.frames_needed(max_updates)
        nw = self.warmup_scans if uses_bev else 0
        kid = spec.kidnap
        if kid is not None and kid.after < 1:
            raise AttemptError(f"attempt {spec.index}: a kidnap after {kid.after} updates (expected >= 1)")
        seq, plan = played_scans(frames, spec.start - nw, nw + n_total,
                                 None if kid is None else spec.start + kid.after - 1,
                                 None if kid is None else kid.to_frame, f"attempt {spec.index} (start {spec.start})")
        stamps, odom = plan.stamp_ns, plan.T_odom_base
        mcl = NdtMcl(self.map, self.filter_cfg.model_copy(update={"init": FILTER_MODE[spec.method]}),
                     np.random.default_rng(np.random.SeedSequence(list(spec.seed))))
        acc = BevAccumulator(self.bev_cfg) if uses_bev and self.bev_cfg is not None else None
        if acc is not None:
            for m in range(nw):
                acc.update(int(stamps[m]), frames.points(int(seq[m])), odom[m])
        err: list[float] = []
        status: list[str] = []
        cpu: list[float] = []
        first_success: int | None = None
        for n in range(n_total):
            if n >= max_updates and (first_success is None or n > first_success + HELD_UPDATES):
                break  # the extra rows only serve a late success's held check
            m = nw + n
            pts = frames.points(int(seq[m]))  # decoding is input, not localisation: outside the clock
            stamp, T_odom = int(stamps[m]), odom[m]
            c0 = self.clock()
            prior = self._prior(spec.method, acc, pts, stamp, T_odom)
            est = mcl.update(pts, stamp, T_odom, prior)
            cpu.append(self.clock() - c0)
            G = plan.T_map_base[m]
            e = float("inf") if est.T_map_base is None else float(np.linalg.norm(est.T_map_base[:3, 3] - G[:3, 3]))
            err.append(e)
            status.append(est.status)
            if observe is not None:
                observe(UpdateView(n, int(seq[m]), est, prior, mcl, G))
            seg_end = spec.kidnap.after if spec.kidnap is not None else max_updates
            if first_success is None and e < SUCCESS_M and n < min(seg_end, max_updates):
                first_success = n
        return AttemptRows(spec, np.asarray(err), tuple(status), np.asarray(cpu), seq[nw:nw + len(err)].copy(),
                           max_updates)

    def _prior(self, method: str, acc: BevAccumulator | None, pts: NDArray[np.float32], stamp: int,
               T_odom: F64) -> PosePrior | None:
        """This scan's seed (timed by the caller): System 1 on the BEV, or Scan Context, or none."""
        if method in SYSTEM1_METHODS:
            pred = self.multi_predictor if method.endswith("_multi") else self.predictor
            assert acc is not None and pred is not None and self.bev_cfg is not None
            b = self.bev_cfg
            res = acc.update(stamp, pts, T_odom)
            f = pred.predict(res.image, resolution_m=b.resolution_m, size_m=b.size_m, z_min_m=b.z_min_m,
                             z_max_m=b.z_max_m, source_stamp_ns=stamp)
            return prior_of(f)
        if method == "sc":
            assert self.retriever is not None
            T = np.asarray(self.retriever.query(pts).T_map_base, np.float64)
            return PosePrior.from_pose(T, self.fixed_position_cov, self.orientation_cov, stamp)
        return None


# ---------------------------------------------------------------------------------------------- figures


@dataclass(frozen=True)
class Outcome:
    """An attempt's figures (module docstring). Times are CPU seconds from the start (update 0 included)
    to and including the update named; updates_to_* count updates (1 = the first). Kidnap fields are None
    without a kidnap: localised_at_kidnap (the filter was `localised` on the update before the jump),
    detected (it declared `lost` after the jump), updates_to_detect, updates_to_relocalise (error < 0.75 m
    again), updates_to_relocalised_declared (`localised` and < 0.75 m again, after detecting)."""

    index: int
    session: str
    method: str
    start: int
    updates: int
    cpu_s: float
    success: bool
    held: bool
    updates_to_success: int | None
    time_s: float | None
    localised: bool
    localised_correct: bool
    updates_to_localised: int | None
    time_to_localised_s: float | None
    false_localised: bool
    false_localised_updates: int
    tracking_error_m: float | None
    kidnapped: bool = False
    localised_at_kidnap: bool | None = None
    detected: bool | None = None
    updates_to_detect: int | None = None
    updates_to_relocalise: int | None = None
    updates_to_relocalised_declared: int | None = None

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


def _first(mask: NDArray[np.bool_], lo: int = 0, hi: int | None = None) -> int | None:
    idx = np.flatnonzero(mask[lo:hi])
    return None if len(idx) == 0 else lo + int(idx[0])


def outcome(rows: AttemptRows) -> Outcome:
    """The figures of one attempt from its per-update rows (module docstring; kidnap: see Outcome)."""
    s, err, cpu = rows.spec, rows.error_m, rows.cpu_s
    st = np.asarray(rows.status)
    n_main = min(rows.max_updates, len(err))
    kid = s.kidnap
    seg_end = min(kid.after, n_main) if kid is not None else n_main  # the segment before any kidnap
    ok = err < SUCCESS_M
    loc = st == "localised"
    cum = np.cumsum(cpu)
    i = _first(ok, 0, seg_end)
    held = i is not None and bool(np.all(ok[i: min(i + HELD_UPDATES + 1, seg_end if kid else len(err))]))
    j = _first(loc, 0, seg_end)
    # the updates between a kidnap and its detection are the detection delay, not a false `localised`
    counted = np.zeros(len(err), bool)
    counted[:n_main] = True
    detect = lost_at = None
    if kid is not None:
        lost_at = _first(st == "lost", kid.after, n_main)
        detect = lost_at if lost_at is not None else n_main
        counted[kid.after: detect] = False
    bad = loc & ~ok & counted
    track = None
    if i is not None:
        after = np.zeros(len(err), bool)
        after[i + 1: n_main] = True
        sel = after & loc & counted
        track = float(np.median(err[sel])) if sel.any() else None
    kw: dict[str, Any] = {}
    if kid is not None:
        was = bool(kid.after >= 1 and loc[kid.after - 1])
        rel = _first(ok, kid.after, n_main)
        decl = _first(loc & ok, lost_at, n_main) if lost_at is not None else None
        kw = {"kidnapped": True, "localised_at_kidnap": was, "detected": lost_at is not None,
              "updates_to_detect": None if lost_at is None else lost_at - kid.after + 1,
              "updates_to_relocalise": None if rel is None else rel - kid.after + 1,
              "updates_to_relocalised_declared": None if decl is None else decl - kid.after + 1}
    return Outcome(
        index=s.index, session=s.session, method=s.method, start=s.start, updates=len(err),
        cpu_s=float(cum[-1]) if len(cum) else 0.0, success=i is not None, held=held,
        updates_to_success=None if i is None else i + 1, time_s=None if i is None else float(cum[i]),
        localised=j is not None, localised_correct=j is not None and bool(ok[j]),
        updates_to_localised=None if j is None else j + 1,
        time_to_localised_s=None if j is None else float(cum[j]),
        false_localised=bool(bad.any()), false_localised_updates=int(bad.sum()), tracking_error_m=track, **kw)
