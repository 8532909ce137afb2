"""Scan Context (Kim & Kim, IROS 2018): the handcrafted place recogniser System 1 is measured against.

The method, as the paper gives it (the choices its authors' code makes where the paper is silent are noted):

1. Descriptor: the scan's points in `base_link` are binned in polar coordinates about the sensor's vertical
   axis, N_r = 20 rings of equal width out to L_max = 80 m (points beyond are dropped) by N_s = 60 sectors of
   6° (sector 0 starts at +x, sectors run counter-clockwise, REP-103). Each bin holds the largest height of its
   points above the ground (z in `base_link` + the base's height above the ground: the paper's heights; its
   code adds the KITTI sensor's 2 m to sensor-frame z), 0 where the bin is empty.
2. Ring key: one number per ring, rotation invariant: the share of occupied bins (the paper, ψ = ‖r‖₀ / N_s)
   or the mean of the ring (the authors' code, the default: it measured better). A KD-tree on the ring keys
   of the database gives the `candidates` (10) nearest.
3. Distance: d(I_q, I_c) = 1 − (1/N) Σ_j cos(c_j^q, c_j^c) over the sector columns, minimised over all N_s
   circular column shifts of the candidate (N counts the columns non-empty in both, as the authors' code
   does, so empty sectors neither help nor hurt). All shifts at once: the sum of column cosines is a circular
   cross-correlation along the sectors, done with an FFT for all candidates together.
4. Estimate: the best candidate's ground-truth pose, turned about its z axis by the best shift
   (yaw_query = yaw_candidate + shift · 360°/N_s).

`ScanContextDb` is the seeding peer `sc` of the evaluation (DESIGN §7): add training scans with their
ground-truth poses, `build()`, then `query(points_base)`. As a script it evaluates retrieval on a dataset:

    .venv/bin/python bench/scancontext.py --data DIR [--split SPLIT] [--query-stride N] [--json]

builds the database from the split's training sessions (a scan every `db_min_travel_m` of travel) and queries
every N-th scan of every test session: per session and overall median/mean translation (3D) and rotation
error, the share within 5 m, ms per query (wall and thread CPU time: descriptor + search + matching, one
thread) and the database size; `--json` prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.cli_support import add_common_arguments, maybe_dump, resolve_config, run_main
from common.config import ServiceConfig
from common.errors import ConfigError, HylocError
from common.geometry import rotation_angle
from services.gp.polar import shift_distances  # the one definition, shared with System 1's verification

F32Array = NDArray[np.float32]
F64Array = NDArray[np.float64]


class ScanContextError(HylocError):
    """The Scan Context database is used before it holds anything, or is given malformed input."""


class ScanContextConfig(ServiceConfig):
    """Scan Context parameters (defaults: the paper's) and the database's subsampling."""

    n_rings: int = Field(default=20, ge=1, description="rings N_r (radial bins)")
    n_sectors: int = Field(default=60, ge=2, description="sectors N_s (azimuth bins); the yaw resolution is 360°/N_s")
    max_range_m: float = Field(default=80.0, gt=0, description="L_max: points farther from the sensor axis are dropped")
    ground_offset_m: float = Field(default=0.35, description="height of base_link above the ground (the simulated "
                                   "Segway's body origin); bin values are z_base + this")
    ring_key: Literal["occupancy", "mean"] = Field(
        default="mean", description="mean: the authors' code (the default: on the small world 85.6 % within 5 m "
        "against 81.8 % for occupancy, bench/RESULTS.md); occupancy: the paper's share of occupied bins")
    candidates: int = Field(default=10, ge=1, description="nearest ring keys compared by the full distance")
    db_min_travel_m: float = Field(default=1.0, ge=0, description="database: a training scan every this much travel")


class ScMatch(NamedTuple):
    """A query's answer: T_map_base (4, 4) float64, the estimate (the retrieved training frame's ground-truth
    pose turned by the best column shift); distance, the Scan Context distance (0 = identical, 1 = unrelated,
    up to 2); db_index, the database entry retrieved (order of `add`)."""

    T_map_base: F64Array
    distance: float
    db_index: int


def scan_context(points_base: NDArray[np.floating[Any]], cfg: ScanContextConfig) -> F32Array:
    """The descriptor of one scan: (N_r, N_s) float32, max height above the ground (m) per polar bin, 0 if empty.

    points_base: (N, 3) metres in base_link (x forward, y left, z up). Ring i covers radii
    [i, i+1) · L_max / N_r about the z axis; sector j covers azimuths [j, j+1) · 2π / N_s from +x, CCW.
    """
    p = np.asarray(points_base)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ScanContextError(f"scan_context: points_base must be (N, 3), found shape {p.shape}")
    x, y = p[:, 0].astype(np.float64), p[:, 1].astype(np.float64)
    z = p[:, 2].astype(np.float64) + cfg.ground_offset_m
    r = np.hypot(x, y)
    keep = (r < cfg.max_range_m) & np.isfinite(z)
    x, y, z, r = x[keep], y[keep], z[keep], r[keep]
    ring = (r * (cfg.n_rings / cfg.max_range_m)).astype(np.int64)
    # arctan2 in (-π, π] -> [0, 2π); a tiny negative angle can round to exactly 2π, hence the clamp
    sector = np.minimum((np.mod(np.arctan2(y, x), 2 * np.pi) * (cfg.n_sectors / (2 * np.pi))).astype(np.int64),
                        cfg.n_sectors - 1)
    flat = np.full(cfg.n_rings * cfg.n_sectors, -np.inf)
    np.maximum.at(flat, ring * cfg.n_sectors + sector, z)
    flat[np.isneginf(flat)] = 0.0
    return flat.reshape(cfg.n_rings, cfg.n_sectors).astype(np.float32)


def ring_key(desc: NDArray[np.floating[Any]], mode: str = "mean") -> F32Array:
    """Rotation-invariant ring key of descriptor(s) (..., N_r, N_s) -> (..., N_r) float32: the share of non-empty
    bins per ring (`occupancy`, the paper's ‖r‖₀ / N_s) or the ring's mean height in m (`mean`)."""
    d = np.asarray(desc)
    if mode == "occupancy":
        return np.count_nonzero(d, axis=-1).astype(np.float32) / np.float32(d.shape[-1])
    if mode == "mean":
        return d.mean(axis=-1, dtype=np.float64).astype(np.float32)
    raise ScanContextError(f"ring_key: mode must be 'occupancy' or 'mean', found {mode!r}")


def yaw_transform(yaw: float) -> F64Array:
    """(4, 4) rotation by `yaw` rad about z (CCW seen from above)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


class ScanContextDb:
    """A database of training scans at ground truth, queried by Scan Context (module docstring).

    add(points_base (N, 3) m in base_link, T_map_base (4, 4)) stores a scan's descriptor and pose; build() makes
    the ring-key KD-tree; query(points_base) -> ScMatch. `query_ms` / `query_cpu_ms` list each query's wall and
    thread CPU time in ms (descriptor + candidate search + matching). Single-threaded by construction.
    """

    def __init__(self, cfg: ScanContextConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else ScanContextConfig()
        self._descs: list[F32Array] = []
        self._poses: list[F64Array] = []
        self.descriptors: F32Array = np.zeros((0, self.cfg.n_rings, self.cfg.n_sectors), np.float32)
        self.T_map_base: F64Array = np.zeros((0, 4, 4))
        self._tree: cKDTree | None = None
        self.query_ms: list[float] = []
        self.query_cpu_ms: list[float] = []

    def __len__(self) -> int:
        return len(self._descs)

    def add(self, points_base: NDArray[np.floating[Any]], T_map_base: NDArray[np.floating[Any]]) -> None:
        """Add one training scan (points (N, 3) m in base_link) taken at ground-truth pose T_map_base (4, 4)."""
        T = np.asarray(T_map_base, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ScanContextError(f"ScanContextDb.add: T_map_base must be a finite (4, 4) matrix, found {T.shape}")
        self._descs.append(scan_context(points_base, self.cfg))
        self._poses.append(T.copy())
        self._tree = None

    def build(self) -> None:
        """Stack what was added and build the ring-key KD-tree (call again after more `add`s)."""
        if not self._descs:
            raise ScanContextError("ScanContextDb.build: the database is empty (expected at least one add())")
        self.descriptors = np.stack(self._descs)
        self.T_map_base = np.stack(self._poses)
        self._tree = cKDTree(ring_key(self.descriptors, self.cfg.ring_key).astype(np.float64))

    def query_descriptor(self, desc: NDArray[np.floating[Any]], exhaustive: bool = False) -> tuple[ScMatch, int]:
        """Match a descriptor (N_r, N_s): the ScMatch and the best column shift (yaw = shift · 2π / N_s).
        exhaustive: compare with every database entry instead of the ring-key candidates (the baseline)."""
        if self._tree is None:
            raise ScanContextError("ScanContextDb.query: call build() after add() and before query()")
        if exhaustive:
            idx = np.arange(len(self.descriptors))
        else:
            k = min(self.cfg.candidates, len(self.descriptors))
            idx = np.atleast_1d(self._tree.query(ring_key(desc, self.cfg.ring_key).astype(np.float64), k=k)[1])
        dist = shift_distances(desc, self.descriptors[idx])
        best_shift = np.argmin(dist, axis=1)
        best = int(np.argmin(dist[np.arange(len(idx)), best_shift]))
        shift = int(best_shift[best])
        i = int(idx[best])
        n = self.cfg.n_sectors
        yaw = 2 * np.pi * (shift if shift <= n // 2 else shift - n) / n
        T = self.T_map_base[i] @ yaw_transform(yaw)
        return ScMatch(T_map_base=T, distance=float(dist[best, shift]), db_index=i), shift

    def query(self, points_base: NDArray[np.floating[Any]], exhaustive: bool = False) -> ScMatch:
        """Place a scan (points (N, 3) m in base_link): the retrieved training pose turned by the best shift.
        exhaustive: every database entry is compared (the baseline of the ring-key search; slow)."""
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        match, _ = self.query_descriptor(scan_context(points_base, self.cfg), exhaustive)
        self.query_cpu_ms.append((time.thread_time_ns() - c0) / 1e6)
        self.query_ms.append((time.perf_counter_ns() - t0) / 1e6)
        return match


def travel_subsample(positions: NDArray[np.floating[Any]], min_travel_m: float) -> NDArray[np.int64]:
    """Indices of a trajectory (K, 3) m kept when the path length since the last kept one reaches min_travel_m
    (the first is always kept): the database takes a scan per metre driven, not per second standing."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, np.int64)
    step = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
    keep, acc = [0], 0.0
    for i in range(1, len(p)):  # sequential by nature (a running reset), K is small
        acc += step[i]
        if acc >= min_travel_m:
            keep.append(i)
            acc = 0.0
    return np.asarray(keep, np.int64)


# ---------------------------------------------------------------------------------------------- evaluation


def _stats(t_err: F64Array, r_err_deg: F64Array, ms: F64Array, cpu_ms: F64Array, nearest_db_m: F64Array
           ) -> dict[str, Any]:
    """Error figures of one set of queries; `db_within_5m` (a database pose within 5 m of the truth) bounds what
    any retrieval of a database pose can reach: the rest are places the training sessions never went."""
    if len(t_err) == 0:
        return {"frames": 0}
    return {"frames": len(t_err),
            "median_trans_m": float(np.median(t_err)), "mean_trans_m": float(np.mean(t_err)),
            "median_rot_deg": float(np.median(r_err_deg)), "mean_rot_deg": float(np.mean(r_err_deg)),
            "within_5m": float(np.mean(t_err < 5.0)), "db_within_5m": float(np.mean(nearest_db_m < 5.0)),
            "median_query_ms": float(np.median(ms)), "mean_query_ms": float(np.mean(ms)),
            "median_query_cpu_ms": float(np.median(cpu_ms))}


def build_database(data: Path, train: Sequence[str], cfg: ScanContextConfig, progress: bool = True) -> ScanContextDb:
    """The database of the training sessions: a scan every cfg.db_min_travel_m of ground-truth travel."""
    from common.nclt import NcltSession
    from common.progress import progress_bar

    db = ScanContextDb(cfg)
    for date in train:
        s = NcltSession.open(data, date)
        for i in progress_bar(travel_subsample(s.T_map_base[:, :3, 3], cfg.db_min_travel_m).tolist(),
                      desc=f"db {date}", unit="scan", disable=not progress, leave=False):
            db.add(s.scan(i).points_base, s.T_map_base[i])
    db.build()
    return db


def evaluate(data: Path, split_path: str | None, cfg: ScanContextConfig, query_stride: int,
             progress: bool = True, baseline_stride: int = 0) -> dict[str, Any]:
    """Build the database from the split's training sessions and query every query_stride-th test scan.
    baseline_stride > 0: every baseline_stride-th of those is also matched exhaustively against the whole
    database (no ring-key search), the baseline in the same run: what the candidate search costs in accuracy
    and saves in time."""
    from common.nclt import NcltSession
    from common.progress import progress_bar
    from common.splits import load_split, world_id

    split = load_split(split_path)
    if not split.test:
        raise ConfigError(f"{split.source}: the split has no test sessions to query")
    t0 = time.perf_counter()
    db = build_database(data, split.train, cfg, progress)
    build_s = time.perf_counter() - t0
    sessions: dict[str, Any] = {}
    db_xyz = cKDTree(db.T_map_base[:, :3, 3])
    all_t, all_r, all_ms, all_cpu, all_near = [], [], [], [], []
    base_db = ScanContextDb(cfg)  # the same entries; its own timing lists
    base_db.descriptors, base_db.T_map_base, base_db._tree = db.descriptors, db.T_map_base, db._tree
    base_t: list[float] = []
    base_pairs: list[tuple[float, float]] = []  # (ring-key search, exhaustive) error on the same frames
    for date in split.test:
        s = NcltSession.open(data, date)
        t_err, r_err = [], []
        near = db_xyz.query(s.T_map_base[::query_stride, :3, 3])[0]
        n0 = len(db.query_ms)
        for q, i in enumerate(progress_bar(range(0, len(s), query_stride), desc=f"query {date}", unit="scan",
                                   disable=not progress, leave=False)):
            points = s.scan(i).points_base
            m = db.query(points)
            T_gt = s.T_map_base[i]
            t_err.append(float(np.linalg.norm(m.T_map_base[:3, 3] - T_gt[:3, 3])))
            r_err.append(float(np.degrees(rotation_angle(m.T_map_base[:3, :3], T_gt[:3, :3]))))
            if baseline_stride and q % baseline_stride == 0:
                b = base_db.query(points, exhaustive=True)
                base_t.append(float(np.linalg.norm(b.T_map_base[:3, 3] - T_gt[:3, 3])))
                base_pairs.append((t_err[-1], base_t[-1]))
        ms, cpu = np.asarray(db.query_ms[n0:]), np.asarray(db.query_cpu_ms[n0:])
        sessions[date] = _stats(np.asarray(t_err), np.asarray(r_err), ms, cpu, near)
        all_t += t_err
        all_r += r_err
        all_ms.append(ms)
        all_cpu.append(cpu)
        all_near.append(near)
    overall = _stats(np.asarray(all_t), np.asarray(all_r), np.concatenate(all_ms), np.concatenate(all_cpu),
                     np.concatenate(all_near))
    baseline: dict[str, Any] = {"frames": len(base_t)}
    if base_t:
        pair = np.asarray(base_pairs)
        baseline.update({
            "within_5m": float(np.mean(pair[:, 1] < 5.0)), "median_trans_m": float(np.median(pair[:, 1])),
            "search_within_5m_same_frames": float(np.mean(pair[:, 0] < 5.0)),
            "median_query_ms": float(np.median(base_db.query_ms)),
            "median_query_cpu_ms": float(np.median(base_db.query_cpu_ms)),
            "speedup_of_search": float(np.median(base_db.query_ms) / overall["median_query_ms"])})
    return {"method": "scancontext", "world_id": world_id(data, split), "data": str(Path(data).resolve()),
            "split": split.to_json(), "config": cfg.model_dump(mode="json"), "query_stride": query_stride,
            "db_size": len(db), "db_build_s": build_s, "total_s": time.perf_counter() - t0,
            "sessions": sessions, "overall": overall, "exhaustive_baseline": baseline}


def _table(result: dict[str, Any]) -> str:
    rows = [f"{'session':<12} {'frames':>6} {'med m':>7} {'mean m':>7} {'med °':>6} {'mean °':>7} {'<5 m':>6} "
            f"{'ms/q':>6} {'db<5 m':>7}"]
    for name, st in [*result["sessions"].items(), ("overall", result["overall"])]:
        if not st["frames"]:
            rows.append(f"{name:<12} {0:>6}")
            continue
        rows.append(f"{name:<12} {st['frames']:>6} {st['median_trans_m']:>7.2f} {st['mean_trans_m']:>7.2f} "
                    f"{st['median_rot_deg']:>6.2f} {st['mean_rot_deg']:>7.2f} {100 * st['within_5m']:>5.1f}% "
                    f"{st['median_query_ms']:>6.2f} {100 * st['db_within_5m']:>6.1f}%")
    b = result["exhaustive_baseline"]
    if b["frames"]:
        rows.append(f"exhaustive baseline on {b['frames']} of those frames: {100 * b['within_5m']:.1f}% within 5 m "
                    f"(ring-key search {100 * b['search_within_5m_same_frames']:.1f}%), {b['median_query_ms']:.1f} "
                    f"ms per query: the search is {b['speedup_of_search']:.1f}x faster")
    rows.append(f"database: {result['db_size']} scans (one per {result['config']['db_min_travel_m']:g} m), "
                f"built in {result['db_build_s']:.1f} s; total {result['total_s']:.1f} s")
    return "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench/scancontext.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", metavar="DIR", help="NCLT root (real or simulated)")
    p.add_argument("--split", metavar="SPLIT", help="split file (default: the shipped paper split)")
    p.add_argument("--query-stride", type=int, default=1, metavar="N",
                   help="query every N-th test scan (1: every scan, the frames of Table I)")
    p.add_argument("--min-travel", type=float, metavar="M", help="database: a training scan every M m of travel")
    p.add_argument("--candidates", type=int, metavar="K", help="ring-key candidates compared in full")
    p.add_argument("--ring-key", choices=["occupancy", "mean"],
                   help="ring key (mean: the authors' code; occupancy: the paper's)")
    p.add_argument("--baseline-stride", type=int, default=10, metavar="B",
                   help="also match every B-th query against the whole database (the baseline; 0: none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print one JSON object of the figures last")
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    from bench.machine_info import machine

    args = build_parser().parse_args(argv)
    cfg = resolve_config(ScanContextConfig, args, {"db_min_travel_m": args.min_travel,
                                                   "candidates": args.candidates, "ring_key": args.ring_key})
    if maybe_dump(cfg, args):
        return 0
    if not args.data:
        raise ConfigError("bench/scancontext.py: --data DIR is required")
    if args.query_stride < 1:
        raise ConfigError(f"bench/scancontext.py: --query-stride must be >= 1, found {args.query_stride}")
    info = machine("numpy", "scipy")
    result = evaluate(Path(args.data), args.split, cfg, args.query_stride, progress=not args.no_progress,
                      baseline_stride=max(args.baseline_stride, 0))
    result["machine"] = info
    print(_table(result))
    if args.json:
        print(json.dumps(result))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
