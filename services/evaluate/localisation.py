"""Table II (DESIGN §7 evaluate, §8 table2.json): the attempt plan, the worker pool and the aggregation.

- Plan: attempt starts drawn uniformly over all frames of the test sessions that leave room for the k−1
  BEV scans before them and max_updates + HELD_UPDATES after; every method runs the same attempts (`uniform`
  optionally only the first N); optional kidnap attempts come after them (their own starts; the jump lands
  uniformly in the session, at least kidnap_min_jump_m from where it left), run by every method but `uniform`
  and reported apart from the Table II rates. The plan is drawn from the base seed alone; attempt i's filter
  generator from (base seed, i), or (filter_seed, i): the same attempts with other particle draws; results do
  not depend on the worker count or the order of completion.
- Workers: spawned processes (never forked: torch and numba start threads), each loading the map, the model
  (and the Scan Context database) once; torch and numba on one thread, so the CPU time of an attempt is that
  of one core (time.thread_time).
- Aggregation (`table2`): per method the §8 fields (success_rate, held_success_rate, mean/std/median time of
  the successes, per_session), plus Wilson 95 % intervals, updates to success, `localised` within
  max_updates (all, and first declaration correct) with its CPU time, false-`localised` rate, tracking error
  after convergence, and the kidnap figures.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError, MapError, ModelError
from common.log import get_logger
from services.evaluate.attempt import (
    HELD_UPDATES,
    SUCCESS_M,
    SYSTEM1_METHODS,
    AttemptRunner,
    AttemptSpec,
    Kidnap,
    Outcome,
    outcome,
)
from services.evaluate.config import LocalisationEvalConfig
from services.evaluate.journal import Journal, fingerprint, open_journal

log = get_logger("evaluate")

#: PAPER_NUMBERS.md Table II (NCLT, 4000 attempts, i7 desktop): per-month success %, overall %, times (s)
PAPER_TABLE2: dict[str, dict[str, Any]] = {
    "Hybrid, GP covariance": {"months": [97.2, 100, 94.4, 94.9, 95.8, 94.7, 81.2, 88.7], "overall": 93.3,
                              "mean_time_s": 1.94, "std_time_s": 3.0, "median_time_s": 0.80},
    "Hybrid, fixed covariance": {"months": [97.7, 99.0, 93.0, 93.5, 94.8, 94.0, 79.7, 88.3], "overall": 92.5,
                                 "mean_time_s": 2.32, "std_time_s": 3.3, "median_time_s": 0.95},
    "NDT-MCL, uniform init": {"months": [62.0, 70.6, 57.3, 59.6, 52.7, 51.7, 37.6, 40.1], "overall": 54.0,
                              "mean_time_s": 154.29, "std_time_s": 46.2, "median_time_s": 157.93},
}
PAPER_MONTHS = ("Feb", "Apr", "May", "Jun", "Aug", "Oct", "Nov", "Dec")
METHOD_LABEL = {"gp": "Hybrid, GP covariance", "fixed": "Hybrid, fixed covariance",
                "uniform": "NDT-MCL, uniform init", "sc": "Scan Context + NDT-MCL (fixed)",
                "gp_multi": "Hybrid, multimodal GP seeds", "fixed_multi": "Hybrid, multimodal, fixed covariance"}
#: spawn keys of the base seed's streams (the filter's generators use (base seed, attempt index))
_PLAN_STREAM, _KIDNAP_STREAM = 1 << 30, (1 << 30) + 1


# ---------------------------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class Planned:
    """One attempt of the plan (method-independent)."""

    index: int
    session: str
    start: int
    kidnap: Kidnap | None = None


def plan_attempts(lengths: dict[str, int], positions: dict[str, NDArray[np.float64]], attempts: int, kidnaps: int,
                  before: int, after: int, kidnap_after: int, kidnap_min_jump_m: float, seed: int) -> list[Planned]:
    """`attempts` starts drawn uniformly over the frames f of the sessions (lengths: frames per session) with
    before <= f <= len - after, then `kidnaps` kidnap attempts (start as above; the jump at update
    kidnap_after lands at a frame g with g <= len - (after - kidnap_after), at least kidnap_min_jump_m from
    the frame it left: positions (K, 3) per session; the farthest of 64 draws when none is that far)."""
    dates = sorted(lengths)
    room = np.array([max(lengths[d] - after - before + 1, 0) for d in dates], np.int64)
    if room.sum() == 0:
        raise ConfigError(f"test sessions {dates} ({[lengths[d] for d in dates]} frames): none has room for an "
                          f"attempt ({before} scans before and {after} after the start)")
    cum = np.cumsum(room)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_PLAN_STREAM,)))
    flat = rng.integers(0, int(cum[-1]), attempts + kidnaps)
    out = []
    for i, x in enumerate(flat.tolist()):
        s = int(np.searchsorted(cum, x, side="right"))
        d = dates[s]
        out.append(Planned(i, d, before + x - int(cum[s] - room[s])))
    krng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_KIDNAP_STREAM,)))
    for p in out[attempts:]:
        n, left = lengths[p.session], p.start + kidnap_after - 1
        hi = n - (after - kidnap_after)
        cand = krng.integers(0, hi + 1, 64)
        dist = np.linalg.norm(positions[p.session][cand] - positions[p.session][left], axis=1)
        far = np.flatnonzero(dist >= kidnap_min_jump_m)
        g = int(cand[far[0]] if len(far) else cand[int(np.argmax(dist))])
        out[p.index] = Planned(p.index, p.session, p.start, Kidnap(kidnap_after, g))
    return out


def tasks_of(plan: Sequence[Planned], methods: Sequence[str], limits: Mapping[str, int], seed: int
             ) -> list[AttemptSpec]:
    """Every (attempt, method) to run: the normal attempts for every method, the kidnap attempts for every
    method but `uniform`. A method in `limits` runs its first N normal attempts and the same share of the
    kidnap attempts (the first ceil(N * kidnaps / attempts)), so a subset costs what its share says."""
    normal = [p for p in plan if p.kidnap is None]
    kidnapped = [p for p in plan if p.kidnap is not None]
    out = []
    for m in methods:
        n = limits.get(m, len(normal))
        n_kid = 0 if m == "uniform" else min(len(kidnapped), math.ceil(n * len(kidnapped) / max(len(normal), 1)))
        for p in normal[:n] + kidnapped[:n_kid]:
            out.append(AttemptSpec(p.index, p.session, p.start, m, (seed, p.index), p.kidnap))
    return out


# ---------------------------------------------------------------------------------------------- workers


def planned_tasks(cfg: LocalisationEvalConfig, sessions: Mapping[str, SessionFrames], k: int
                  ) -> tuple[list[Planned], list[AttemptSpec]]:
    """The run's plan (from the base seed) and its tasks (seeded by cfg.filters_seed) over the test sessions,
    with room for System 1's k−1 BEV scans before each start."""
    if cfg.kidnaps and not cfg.kidnap_after < cfg.max_updates:
        raise ConfigError(f"kidnap_after {cfg.kidnap_after}: expected fewer than max_updates {cfg.max_updates}")
    plan = plan_attempts({d: len(s.stamps_ns) for d, s in sessions.items()},
                         {d: s.T_map_base[:, :3, 3] for d, s in sessions.items()}, cfg.attempts, cfg.kidnaps,
                         k - 1, cfg.max_updates + HELD_UPDATES, cfg.kidnap_after, cfg.kidnap_min_jump_m, cfg.seed)
    return plan, tasks_of(plan, cfg.methods, cfg.run_limits(), cfg.filters_seed)


class SessionFrames:
    """A test session as the attempt's Frames (common.nclt.NcltSession, scans decoded on demand)."""

    def __init__(self, root: str, date: str) -> None:
        from common.nclt import NcltSession

        self.session = NcltSession.open(root, date)
        self.date = date
        self.stamps_ns = self.session.stamps_ns
        self.T_map_base = self.session.T_map_base
        self.T_odom_base = self.session.T_odom_base

    def points(self, i: int) -> NDArray[np.float32]:
        return np.asarray(self.session.scan(i).points_base, np.float32)


@dataclass(frozen=True)
class WorkerSetup:
    """What a worker loads once (picklable: the spawn start method sends it)."""

    data: str
    map_path: str
    model_path: str | None
    filter_json: str
    retriever: Any = None  # bench/scancontext.py ScanContextDb, built once in the parent
    components_json: str | None = None  # MultimodalConfig for the _multi methods (None: none of them run)
    turned_choice: bool = False  # System 1's seeds with the turned view too (services.gp.turned)


_RUNNER: AttemptRunner | None = None
_SESSIONS: dict[str, SessionFrames] = {}
_DATA = ""
_PARENT: int | None = None  # a pool worker's parent pid (init_pool_worker); None in the evaluation's own process


def init_worker(setup: WorkerSetup) -> None:
    """Load the systems once per process, all on one thread (the CPU-time figure is one core's)."""
    global _RUNNER, _DATA
    _RUNNER = make_runner(setup)
    _DATA = setup.data
    _SESSIONS.clear()


def make_runner(setup: WorkerSetup) -> AttemptRunner:
    """The systems of a setup loaded (map, filter config, System 1, the Scan Context retriever), torch, BLAS and
    numba on one thread."""
    import torch
    from threadpoolctl import threadpool_limits

    from common.ndt_map import NdtMap
    from services.bev.config import BevConfig
    from services.gp.multimodal import MultimodalConfig, load_model_and_bank
    from services.gp.serve import SeedPredictor
    from services.mcl.config import MclConfig

    torch.set_num_threads(1)
    # numpy's BLAS too: two workers' default pools spinning on two cores made the map places' matmuls 8× slower
    threadpool_limits(1, user_api="blas")
    try:
        import numba

        numba.set_num_threads(1)
    except (ImportError, ValueError):
        pass
    predictor = bev = multi = None
    if setup.model_path is not None:
        net, meta, bank = load_model_and_bank(setup.model_path)
        predictor = SeedPredictor(net, meta, setup.model_path, turned_choice=setup.turned_choice)
        bev = BevConfig.model_validate(meta["bev_config"])
        if setup.components_json is not None:
            multi = SeedPredictor(net, meta, setup.model_path,
                                  multimodal=MultimodalConfig.model_validate_json(setup.components_json),
                                  bank=bank, turned_choice=setup.turned_choice)
    return AttemptRunner(NdtMap.load(setup.map_path), MclConfig.model_validate_json(setup.filter_json),
                         predictor, bev, setup.retriever, multi_predictor=multi)


def init_pool_worker(setup: WorkerSetup) -> None:
    """init_worker in a pool's worker process, which also remembers its parent: see run_task."""
    global _PARENT
    _PARENT = os.getppid()
    init_worker(setup)


def run_task(spec: AttemptSpec, max_updates: int) -> Outcome:
    """One attempt in this worker (init_worker first). A pool worker whose parent is gone (the evaluation was
    killed: SIGTERM or SIGKILL give it no time to stop its pool) exits instead: its results go nowhere, and the
    queued attempts would keep the cores busy for minutes (one run left two such workers on a 2-core machine)."""
    if _PARENT is not None and os.getppid() != _PARENT:
        os._exit(1)
    assert _RUNNER is not None, "init_worker was not called"
    if spec.session not in _SESSIONS:
        _SESSIONS[spec.session] = SessionFrames(_DATA, spec.session)
        if len(_SESSIONS) == 1:  # this worker's first attempt: no first-call costs in its time
            _RUNNER.warm_up(_SESSIONS[spec.session], spec.start)
    return outcome(_RUNNER.run(spec, _SESSIONS[spec.session], max_updates))


def execution_order(tasks: Sequence[AttemptSpec]) -> list[int]:
    """Task positions, methods interleaved so that every method advances through its own list at the same
    pace: any prefix of the run (a run stopped early, a journal part-way) holds the same share of each
    method's attempts, and the long `uniform` attempts are spread over the run instead of queued at its end."""
    count: dict[str, int] = {}
    for t in tasks:
        count[t.method] = count.get(t.method, 0) + 1
    seen: dict[str, int] = {}
    pace = []
    for k, t in enumerate(tasks):
        i = seen.get(t.method, 0)
        seen[t.method] = i + 1
        pace.append(((i + 0.5) / count[t.method], k))
    return [k for _, k in sorted(pace)]


def run_tasks(setup: WorkerSetup, tasks: Sequence[AttemptSpec], max_updates: int, workers: int,
              progress: bool = True, done: dict[int, Outcome] | None = None,
              journal: Journal | None = None, budget_s: float | None = None) -> dict[int, Outcome]:
    """Run every task not in `done` (in this process when workers == 1, else in a spawned pool) in
    execution_order, each finished one appended to `journal`; {task position: outcome}. With budget_s no task
    starts after that many seconds: the ones running finish, the rest stay undone (fewer keys)."""
    from common.progress import progress_bar

    out: dict[int, Outcome] = dict(done or {})
    todo = [k for k in execution_order(tasks) if k not in out]
    deadline = None if budget_s is None else time.perf_counter() + budget_s

    def over() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    def finished(k: int, o: Outcome) -> None:
        out[k] = o
        if journal is not None:
            journal.add(k, o)
        bar.set_postfix_str(tasks[k].method, refresh=False)
        bar.update(1)

    with progress_bar(total=len(tasks), initial=len(tasks) - len(todo), desc="attempts", unit="attempt",
                      disable=not progress) as bar:
        if not todo:
            pass
        elif workers == 1:
            init_worker(setup)
            for k in todo:
                if over():
                    break
                finished(k, run_task(tasks[k], max_updates))
        else:
            # spawn: a fork would copy torch's and numba's thread pools mid-state
            pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=init_pool_worker,
                                       initargs=(setup,))
            try:
                futs = {pool.submit(run_task, tasks[k], max_updates): k for k in todo}
                for f in as_completed(futs):
                    if f.cancelled():
                        continue
                    finished(futs[f], f.result())
                    if over():
                        for g in futs:  # queued ones never start; the running ones still come in above
                            g.cancel()
            except BaseException:
                # Ctrl-C or a failed attempt: drop the queued runs (the journal keeps the finished ones)
                # instead of waiting for every one of them, as leaving the pool's `with` would
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown()
    return {k: out[k] for k in sorted(out)}


# ---------------------------------------------------------------------------------------------- figures


def wilson(k: int, n: int, z: float = 1.959963984540054) -> list[float] | None:
    """Wilson score interval [lo, hi] of a rate k/n (95 % by default); None for n = 0."""
    if n == 0:
        return None
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [max(0.0, c - h), min(1.0, c + h)]


def _stats(x: Iterable[float | int | None], prefix: str) -> dict[str, float | None]:
    a = np.asarray([v for v in x if v is not None], np.float64)
    return {f"median_{prefix}": float(np.median(a)) if len(a) else None,
            f"mean_{prefix}": float(np.mean(a)) if len(a) else None}


def method_figures(outs: Sequence[Outcome], dates: Sequence[str]) -> dict[str, Any]:
    """Table II's row of one method over its normal (not kidnapped) attempts, plus the kidnap figures."""
    main = [o for o in outs if not o.kidnapped]
    kid = [o for o in outs if o.kidnapped]
    n = len(main)
    succ = sum(o.success for o in main)
    held = sum(o.held for o in main)
    times = np.asarray([o.time_s for o in main if o.success], np.float64)
    loc = [o for o in main if o.localised]
    loc_ok = sum(o.localised_correct for o in main)
    false = sum(o.false_localised for o in main)
    fig: dict[str, Any] = {
        "attempts": n,
        "success_rate": succ / n if n else None,
        "held_success_rate": held / n if n else None,
        "mean_time_s": float(np.mean(times)) if len(times) else None,
        "std_time_s": float(np.std(times, ddof=1)) if len(times) > 1 else None,
        "median_time_s": float(np.median(times)) if len(times) else None,
        "per_session": {},
        "success_rate_ci95": wilson(succ, n),
        "held_success_rate_ci95": wilson(held, n),
        **_stats((o.updates_to_success for o in main), "updates_to_success"),
        "localised_within_share": len(loc) / n if n else None,
        "localised_within_ci95": wilson(len(loc), n),
        "localised_correct_within_share": loc_ok / n if n else None,
        **_stats((o.time_to_localised_s for o in loc), "time_to_localised_s"),
        **_stats((o.updates_to_localised for o in loc), "updates_to_localised"),
        "false_localised_rate": false / n if n else None,
        "false_localised_ci95": wilson(false, n),
        "false_localised_attempts": false,
        **_stats((o.tracking_error_m for o in main), "tracking_error_m"),
        "mean_cpu_s_per_update": (float(sum(o.cpu_s for o in main) / max(sum(o.updates for o in main), 1))
                                  if n else None),
    }
    for d in dates:
        rows = [o for o in main if o.session == d]
        t = [o.time_s for o in rows if o.time_s is not None]
        fig["per_session"][d] = {"attempts": len(rows),
                                 "success_rate": sum(o.success for o in rows) / len(rows) if rows else None,
                                 "held_success_rate": sum(o.held for o in rows) / len(rows) if rows else None,
                                 "median_time_s": float(np.median(t)) if t else None}
    if kid:
        k = len(kid)
        before = [o for o in kid if o.localised_at_kidnap]
        det = [o for o in before if o.detected]
        fig["kidnap"] = {
            "attempts": k,
            "localised_at_kidnap": len(before),
            "detected_share": len(det) / len(before) if before else None,
            "detected_ci95": wilson(len(det), len(before)),
            **_stats((o.updates_to_detect for o in det), "updates_to_detect"),
            "relocalised_share": sum(o.updates_to_relocalise is not None for o in kid) / k,
            **_stats((o.updates_to_relocalise for o in kid), "updates_to_relocalise"),
            "relocalised_declared_share": sum(o.updates_to_relocalised_declared is not None for o in kid) / k,
            **_stats((o.updates_to_relocalised_declared for o in kid), "updates_to_relocalised_declared"),
        }
    return fig


def table2(outs: Sequence[Outcome], methods: Sequence[str], dates: Sequence[str]) -> dict[str, Any]:
    """The `methods` section of table2.json."""
    return {m: method_figures([o for o in outs if o.method == m], dates) for m in methods}


PAIRED_KEYS = ("attempts", "success_rate", "success_rate_ci95", "held_success_rate", "mean_time_s",
               "median_time_s", "localised_within_share", "false_localised_rate")


def paired(outs: Sequence[Outcome], methods: Sequence[str], limits: Mapping[str, int]) -> dict[str, Any]:
    """Every method on the same first N normal attempts, for each N a method was limited to (`method_attempts`):
    {str(N): {method: PAIRED_KEYS figures}} over the methods that ran all N, so a subset method is compared with
    the others on its own attempts, not on a larger, differently drawn set."""
    doc: dict[str, Any] = {}
    for n in sorted(set(limits.values())):
        ran = [m for m in methods if limits.get(m, n) >= n]
        doc[str(n)] = {m: {k: v for k, v in method_figures(
            [o for o in outs if o.method == m and not o.kidnapped and o.index < n], []).items() if k in PAIRED_KEYS}
            for m in ran}
    return doc


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _success(f: dict[str, Any]) -> str:
    """A method's success rate (%) with its Wilson interval, "74.9 [72.1, 77.5]"."""
    ci = f["success_rate_ci95"]
    return f"{_pct(f['success_rate'])} [{_pct(ci[0]) if ci else '-'}, {_pct(ci[1]) if ci else '-'}]"


def table2_markdown(doc: dict[str, Any]) -> str:
    """Table II as Markdown: per-session success (%), overall, held, times; the paper's rows beside."""
    methods: dict[str, Any] = doc["methods"]
    dates = sorted({d for f in methods.values() for d in f["per_session"]})
    cfg = doc["config"]
    lines = [f"# Table II: localisation success and time ({cfg.get('world_id', '')})", "",
             f"Success: 3D position error < {SUCCESS_M} m within {cfg['evaluate']['max_updates']} updates; held: "
             f"it stays < {SUCCESS_M} m for the next {HELD_UPDATES}. Times: CPU seconds (one thread) of BEV + seed "
             "+ MCL from the start to the first success, over the successes. [lo, hi]: Wilson 95 % interval.", ""]
    ev = cfg["evaluate"]
    if ev.get("filter_seed") is not None:
        lines += [f"Attempts of base seed {ev['seed']}, their filters' particles drawn from filter seed "
                  f"{ev['filter_seed']}.", ""]
    if "partial" in doc:
        p = doc["partial"]
        lines += [f"**Partial run**: the time budget ran out after {p['runs_done']} of {p['runs_planned']} runs "
                  "(every method the same share of its attempts, in plan order); `--resume` runs the rest.", ""]
    lines += [
             "| method | " + " | ".join(dates) + " | attempts | success % | held % | mean time (s) | median time (s) |",
             "|---" * (len(dates) + 6) + "|"]
    for m, f in methods.items():
        lines.append(f"| {METHOD_LABEL.get(m, m)} | "
                     + " | ".join(_pct(f["per_session"][d]["success_rate"]) for d in dates)
                     + f" | {f['attempts']} | {_success(f)} | {_pct(f['held_success_rate'])} | "
                       f"{_num(f['mean_time_s'])} ± {_num(f['std_time_s'])} | {_num(f['median_time_s'], '.3f')} |")
    lines += ["", "| method | localised within (%) | first declaration right (%) | median CPU to localised (s) | "
              "false localised (%) | median updates to success | tracking error median (m) |",
              "|---|---|---|---|---|---|---|"]
    for m, f in methods.items():
        lines.append(f"| {METHOD_LABEL.get(m, m)} | {_pct(f['localised_within_share'])} | "
                     f"{_pct(f['localised_correct_within_share'])} | {_num(f['median_time_to_localised_s'], '.3f')} | "
                     f"{_pct(f['false_localised_rate'])} | {_num(f['median_updates_to_success'], '.1f')} | "
                     f"{_num(f['median_tracking_error_m'], '.3f')} |")
    for n, rows in doc.get("paired", {}).items():
        lines += ["", f"The same first {n} attempts for every method that ran them:", "",
                  "| method | attempts | success % | held % | mean time (s) | median time (s) | localised within (%) "
                  "| false localised (%) |", "|---|---|---|---|---|---|---|---|"]
        for m, f in rows.items():
            lines.append(f"| {METHOD_LABEL.get(m, m)} | {f['attempts']} | {_success(f)} | "
                         f"{_pct(f['held_success_rate'])} | {_num(f['mean_time_s'])} | "
                         f"{_num(f['median_time_s'], '.3f')} | {_pct(f['localised_within_share'])} | "
                         f"{_pct(f['false_localised_rate'])} |")
    kid = {m: f["kidnap"] for m, f in methods.items() if "kidnap" in f}
    if kid:
        lines += ["", "Kidnaps (jump within the session; stamps monotonic, odometry continuous):", "",
                  "| method | kidnaps | localised at the jump | detected (%) | median updates to detect | "
                  "re-localised (%) | median updates to re-localise |", "|---|---|---|---|---|---|---|"]
        for m, k in kid.items():
            lines.append(f"| {METHOD_LABEL.get(m, m)} | {k['attempts']} | {k['localised_at_kidnap']} | "
                         f"{_pct(k['detected_share'])} | {_num(k['median_updates_to_detect'], '.1f')} | "
                         f"{_pct(k['relocalised_share'])} | {_num(k['median_updates_to_relocalise'], '.1f')} |")
    lines += ["", "The paper (NCLT, 4000 attempts over three methods, an i7 desktop; months, not our sessions):", "",
              "| method | " + " | ".join(PAPER_MONTHS) + " | overall | mean time (s) | median time (s) |",
              "|---" * (len(PAPER_MONTHS) + 4) + "|"]
    for name, p in PAPER_TABLE2.items():
        lines.append(f"| {name} (paper) | " + " | ".join(f"{v:g}" for v in p["months"])
                     + f" | {p['overall']} % | {p['mean_time_s']} ± {p['std_time_s']} | {p['median_time_s']} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- the command


def scan_context_database(cfg: LocalisationEvalConfig, train: Sequence[str]) -> Any:
    """The Scan Context database of the training sessions (bench/scancontext.py, imported at run time: it is a
    benchmark's module, present in a source checkout, not part of the shipped services)."""
    source_tree = Path(__file__).resolve().parents[2]  # a checkout (or editable install) has bench/ there
    if (source_tree / "bench" / "scancontext.py").is_file() and str(source_tree) not in sys.path:
        sys.path.append(str(source_tree))  # spawned workers inherit sys.path, so they can unpickle the database
    try:
        sc = importlib.import_module("bench.scancontext")
    except ImportError as e:
        raise ConfigError(f"method sc needs bench/scancontext.py (the Scan Context baseline) importable from the "
                          f"working directory, found none ({e}): run from the hyloc source tree or drop sc from "
                          f"--methods") from e
    return sc.build_database(Path(cfg.data or ""), list(train), sc.ScanContextConfig.model_validate(cfg.sc),
                             progress=cfg.progress)


def evaluate_localisation(cfg: LocalisationEvalConfig) -> dict[str, Any]:
    """Run Table II's protocol; write table2.json, table2.md, attempts.jsonl and PNGs to cfg.out; return the doc."""
    from common.ndt_map import NdtMap
    from common.splits import load_split, world_id
    from services.evaluate.plots import time_cdf_png, time_per_session_png
    from services.gp.multimodal import load_model_and_bank

    assert cfg.data and cfg.map and cfg.out
    t_wall = time.perf_counter()
    split = load_split(cfg.split)
    world = world_id(cfg.data, split)
    ndt_map = NdtMap.load(cfg.map)
    if ndt_map.world_id != world:
        raise MapError(f"{cfg.map}: map of world {ndt_map.world_id!r}, but {cfg.data} with this split is world "
                       f"{world!r} (built from another dataset or split)")
    needs_model = any(m in SYSTEM1_METHODS for m in cfg.methods)
    meta: dict[str, Any] = {}
    k = 1
    if needs_model:
        if not cfg.model:
            raise ConfigError("hyloc evaluate localisation: methods gp and fixed need --model MODEL")
        _, meta, bank = load_model_and_bank(cfg.model)
        if meta.get("world_id") != world:
            raise ModelError(f"{cfg.model}: model of world {meta.get('world_id')!r}, but {cfg.data} with this split "
                             f"is world {world!r} (trained on another dataset or split)")
        k = int(meta["bev_config"]["k"])
        if any(m.endswith("_multi") for m in cfg.methods) and bank is None:
            raise ModelError(f"{cfg.model}: methods gp_multi and fixed_multi need the model's place bank, and it has "
                             f"none (add one: hyloc gp bank --model {cfg.model} --data DIR)")
    plan, tasks = planned_tasks(cfg, {d: SessionFrames(cfg.data, d) for d in split.test}, k)
    limits = cfg.run_limits()
    # the journal first: one of another run is refused before minutes of Scan Context database are built
    out = Path(cfg.out)
    fp = fingerprint(cfg.model_dump(mode="json"), world, cfg.map, cfg.model if needs_model else None)
    journal, done = open_journal(out, fp, tasks, cfg.resume)
    if done:
        log.info("evaluate localisation: resuming: %d of %d runs done in %s", len(done), len(tasks), journal.path)
    try:
        retriever = scan_context_database(cfg, split.train) if "sc" in cfg.methods else None
        multi = any(m.endswith("_multi") for m in cfg.methods)
        setup = WorkerSetup(cfg.data, cfg.map, cfg.model if needs_model else None, cfg.filter.model_dump_json(),
                            retriever, cfg.components.model_dump_json() if multi else None, cfg.turned_choice)
        log.info("evaluate localisation: %d attempts (%d kidnapped) x %s = %d runs on %d worker(s)", cfg.attempts,
                 cfg.kidnaps, ",".join(cfg.methods), len(tasks), cfg.workers)
        t_run = time.perf_counter()
        budget_s = None if cfg.budget_minutes is None else 60.0 * cfg.budget_minutes
        ran = run_tasks(setup, tasks, cfg.max_updates, cfg.workers, cfg.progress, done, journal, budget_s)
        t_run = time.perf_counter() - t_run
    finally:
        journal.close(remove=False)
    outs = list(ran.values())
    partial = len(ran) < len(tasks)
    if partial:
        log.warning("evaluate localisation: the budget of %.1f min ran out after %d of %d runs: the tables cover "
                    "those (each method's share alike); the same command with --resume runs the rest",
                    cfg.budget_minutes, len(ran), len(tasks))
    dates = list(split.test)
    doc: dict[str, Any] = {"methods": table2(outs, cfg.methods, dates), "config": {
        "evaluate": cfg.model_dump(mode="json"), "world_id": world, "success_m": SUCCESS_M,
        "held_updates": HELD_UPDATES,
        "plan": {d: sum(p.session == d and p.kidnap is None for p in plan) for d in dates},
        "model_stage": meta.get("stage"), "model_epoch": meta.get("epoch"), "bev_config": meta.get("bev_config"),
        "machine": {"cpus": os.cpu_count()},
        "seconds": {"attempts_wall": round(t_run, 2), "total_wall": round(time.perf_counter() - t_wall, 2),
                    "attempts_cpu": round(sum(o.cpu_s for o in outs), 2),
                    "runs_resumed": len(done)}}}
    if limits:
        doc["paired"] = paired(outs, cfg.methods, limits)
    if partial:
        doc["partial"] = {"runs_done": len(ran), "runs_planned": len(tasks),
                          "per_method": {m: [sum(o.method == m for o in outs), sum(t.method == m for t in tasks)]
                                         for m in cfg.methods}}
    (out / "table2.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "table2.md").write_text(table2_markdown(doc))
    with (out / "attempts.jsonl").open("w") as f:
        for o in outs:
            f.write(json.dumps(o.as_json()) + "\n")
    if not partial:
        journal.path.unlink()  # attempts.jsonl now holds every outcome
    main = [o for o in outs if not o.kidnapped]
    time_per_session_png(main, cfg.methods, dates, out / "table2_time_per_session.png",
                         f"Time to localise per session ({Path(cfg.data).name})")
    time_cdf_png(main, cfg.methods, out / "table2_time_cdf.png",
                 f"Time to localise, failures censored ({Path(cfg.data).name})", SUCCESS_M)
    return doc
