"""Benchmark System 2 (NDT-MCL): one filter update with full simulated HDL-32E scans.

Data: a `hyloc sim --preset tiny` world at the real HDL-32E azimuth step (0.16°, ~60-70k points per
scan), two training sessions for the map (1 m cells) and one test session to localise in (made once,
cached in --data). Measured in the same run:

1. Update time for 250, 500, 1000, 2000 particles (half propagated, half fresh seeds: the paper's
   "500 nominal, up to 1000 with seeds" at 1000), `gp` mode with seeds from noisy ground truth and
   resampling every update (the full Algorithm 1 path), with a breakdown by phase (scan -> cells,
   motion, seeds, likelihood, estimate, resampling), median over the updates after a warm-up.
2. The likelihood kernel alone at 1000 particles on the same scan cells: the numba kernel used
   (vectorised, single thread), the same on 2 threads, a scalar numba loop (array-of-structures,
   libm exp: what the kernel was before it vectorised), numpy and torch versions of the same D2D score,
   and the 'floor': the same map-cell gathers with no arithmetic (the memory limit of this kernel).
3. Ratios: against the paper's 73 ms per iteration (i7 desktop) and the 10 ms target.

    .venv/bin/python bench/mcl.py [--data DIR] [--updates 60] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numba as nb
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.score_floor import gather_floor
from common.geometry import make_transform
from common.nclt import NcltSession
from common.ndt_map import NdtMap, NdtMapConfig
from services.map.__main__ import build_map
from services.mcl.config import MclConfig
from services.mcl.core import PHASES, NdtMcl
from services.mcl.ndt_score import (
    ScoreMap,
    d2d_constants,
    scan_soa,
    score_kernel,
    score_kernel_parallel,
)
from services.mcl.seeding import PosePrior

PAPER_MS = 73.0
TARGET_MS = 10.0
TRAIN = ("2012-01-08", "2012-01-15")
TEST = "2012-02-12"


def make_data(root: Path) -> tuple[Path, Path]:
    """Simulate (once) and build the map (once); returns (NCLT root, map path)."""
    root.mkdir(parents=True, exist_ok=True)
    if not (root / ".complete").exists():
        cfg = root / "sim_config.json"
        cfg.write_text(json.dumps({"lidar": {"azimuth_step_deg": 0.16},
                                   "route": {"scans_per_session": [160, 160]}}))
        subprocess.run([sys.executable, "-m", "services.sim", "--preset", "tiny", "--out", str(root),
                        "--config", str(cfg), "--no-progress", "--sessions", *TRAIN, TEST], check=True)
        (root / ".complete").write_text("ok\n")
    split = root / "split.json"
    split.write_text(json.dumps({"name": "bench", "train": list(TRAIN), "test": [TEST]}))
    map_path = root / "map.npz"
    if not map_path.exists():
        build_map(root, str(split), NdtMapConfig(), progress=False).save(map_path)
    return root, map_path


# ---------------------------------------------------------------------- alternative kernels


@nb.njit(cache=True, fastmath=True)
def scalar_kernel(R, t, mu_s, cov_s, grid, dims, inv_res, mu_m, cov_m, d1, d2, out):  # pragma: no cover
    """The same D2D loop as the kernel used, unrolled the same way but scalar: array-of-structures
    float32 cells, early `continue` for cells outside the map, libm exp and numba's default error model
    (a division-by-zero check), any of which stops LLVM from vectorising it."""
    half = np.float32(0.5 * d2)
    two = np.float32(2.0)
    nx, ny, nz = dims[0], dims[1], dims[2]
    for p in range(R.shape[0]):
        r00, r01, r02 = R[p, 0, 0], R[p, 0, 1], R[p, 0, 2]
        r10, r11, r12 = R[p, 1, 0], R[p, 1, 1], R[p, 1, 2]
        r20, r21, r22 = R[p, 2, 0], R[p, 2, 1], R[p, 2, 2]
        acc = 0.0
        for i in range(mu_s.shape[0]):
            ux, uy, uz = mu_s[i, 0], mu_s[i, 1], mu_s[i, 2]
            mx = r00 * ux + r01 * uy + r02 * uz + t[p, 0]
            my = r10 * ux + r11 * uy + r12 * uz + t[p, 1]
            mz = r20 * ux + r21 * uy + r22 * uz + t[p, 2]
            gx = int(np.floor(mx * inv_res))
            gy = int(np.floor(my * inv_res))
            gz = int(np.floor(mz * inv_res))
            if gx < 0 or gy < 0 or gz < 0 or gx >= nx or gy >= ny or gz >= nz:
                continue
            j = grid[(gx * ny + gy) * nz + gz]
            if j < 0:
                continue
            dx, dy, dz = mx - mu_m[j, 0], my - mu_m[j, 1], mz - mu_m[j, 2]
            c0, c1, c2, c3, c4, c5 = cov_s[i, 0], cov_s[i, 1], cov_s[i, 2], cov_s[i, 3], cov_s[i, 4], cov_s[i, 5]
            a00 = r00 * c0 + r01 * c1 + r02 * c2
            a01 = r00 * c1 + r01 * c3 + r02 * c4
            a02 = r00 * c2 + r01 * c4 + r02 * c5
            a10 = r10 * c0 + r11 * c1 + r12 * c2
            a11 = r10 * c1 + r11 * c3 + r12 * c4
            a12 = r10 * c2 + r11 * c4 + r12 * c5
            a20 = r20 * c0 + r21 * c1 + r22 * c2
            a21 = r20 * c1 + r21 * c3 + r22 * c4
            a22 = r20 * c2 + r21 * c4 + r22 * c5
            s00 = a00 * r00 + a01 * r01 + a02 * r02 + cov_m[j, 0]
            s01 = a00 * r10 + a01 * r11 + a02 * r12 + cov_m[j, 1]
            s02 = a00 * r20 + a01 * r21 + a02 * r22 + cov_m[j, 2]
            s11 = a10 * r10 + a11 * r11 + a12 * r12 + cov_m[j, 3]
            s12 = a10 * r20 + a11 * r21 + a12 * r22 + cov_m[j, 4]
            s22 = a20 * r20 + a21 * r21 + a22 * r22 + cov_m[j, 5]
            i00 = s11 * s22 - s12 * s12
            i01 = s02 * s12 - s01 * s22
            i02 = s01 * s12 - s02 * s11
            i11 = s00 * s22 - s02 * s02
            i12 = s01 * s02 - s00 * s12
            i22 = s00 * s11 - s01 * s01
            det = s00 * i00 + s01 * i01 + s02 * i02
            q = (dx * (dx * i00 + two * (dy * i01 + dz * i02)) + dy * (dy * i11 + two * dz * i12)
                 + dz * dz * i22) / det
            acc += np.exp(-half * q)
        out[p] = -d1 * acc


def numpy_score(R, t, sc, smap, d1, d2, xp=np, grid=None, mc=None):  # type: ignore[no-untyped-def]
    """The same score with array operations over particles × cells (numpy, or torch via xp=torch)."""
    mu = sc[0:3].T
    cs = sc[3:9].T
    xv = sc[9]
    m = xp.einsum("pij,cj->pci", R, mu) + t[:, None, :]
    g = xp.floor(m / smap.resolution).long() if xp is not np else np.floor(m / smap.resolution).astype(np.int64)
    dims = [int(v) for v in smap.dims]
    inside = (g[..., 0] >= 0) & (g[..., 0] < dims[0]) & (g[..., 1] >= 0) & (g[..., 1] < dims[1]) \
        & (g[..., 2] >= 0) & (g[..., 2] < dims[2])
    gx = g[..., 0].clamp(0, dims[0] - 1) if xp is not np else np.clip(g[..., 0], 0, dims[0] - 1)
    gy = g[..., 1].clamp(0, dims[1] - 1) if xp is not np else np.clip(g[..., 1], 0, dims[1] - 1)
    gz = g[..., 2].clamp(0, dims[2] - 1) if xp is not np else np.clip(g[..., 2], 0, dims[2] - 1)
    j = grid[(gx * dims[1] + gy) * dims[2] + gz]
    valid = inside & (j >= 0)
    j = j.clamp(min=0) if xp is not np else np.maximum(j, 0)
    mcj = mc[:, j]  # (9, P, C)
    d = m - xp.stack([mcj[0], mcj[1], mcj[2]], -1)
    c = [cs[:, k] for k in range(6)]
    C = xp.stack([xp.stack([c[0], c[1], c[2]], -1), xp.stack([c[1], c[3], c[4]], -1),
                  xp.stack([c[2], c[4], c[5]], -1)], -2)  # (C, 3, 3)
    S = xp.einsum("pik,ckl,pjl->pcij", R, C, R)
    S[..., 0, 0] += mcj[3] + xv
    S[..., 0, 1] += mcj[4]
    S[..., 1, 0] += mcj[4]
    S[..., 0, 2] += mcj[5]
    S[..., 2, 0] += mcj[5]
    S[..., 1, 1] += mcj[6] + xv
    S[..., 1, 2] += mcj[7]
    S[..., 2, 1] += mcj[7]
    S[..., 2, 2] += mcj[8] + xv
    q = (d[..., None, :] @ xp.linalg.solve(S, d[..., None]))[..., 0, 0]
    e = xp.exp(-0.5 * d2 * q) * valid
    return -d1 * e.sum(-1)


def best_ms(fn, repeat: int = 7) -> float:  # type: ignore[no-untyped-def]
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * min(ts)


# ---------------------------------------------------------------------- benchmarks


def bench_updates(ndt_map: NdtMap, session: NcltSession, scans: list[np.ndarray], n_total: int,
                  n_updates: int, warmup: int) -> dict[str, float]:
    half = n_total // 2
    cfg = MclConfig(init="gp", n_sys2=half, n_sys1=n_total - half, neff_gate=0.0)
    mcl = NdtMcl(ndt_map, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    per: dict[str, list[float]] = {k: [] for k in (*PHASES, "total")}
    sizes = []
    for n in range(n_updates):
        k = n % len(scans)
        G = session.T_map_base[k]
        noisy = make_transform(G[:3, :3], G[:3, 3] + rng.normal(0, 1.0, 3) * [1, 1, 0.2])
        seed = PosePrior.from_pose(noisy, np.diag([1.0, 1.0, 0.1]), np.diag([0.0025, 0.0025, 0.01]),
                              int(session.stamps_ns[k]))
        est = mcl.update(scans[k], int(session.stamps_ns[k]), session.T_odom_base[k], seed)
        if n >= warmup:
            for ph in PHASES:
                per[ph].append(est.timings_ms.get(ph, 0.0))
            per["total"].append(est.update_ms)
            sizes.append(est.n_particles)
    out = {f"{k}_ms": float(np.median(v)) for k, v in per.items()}
    out["particles_weighted"] = float(np.median(sizes))
    out["scan_cells"] = float(est.n_scan_cells)
    return out


def bench_kernels(ndt_map: NdtMap, session: NcltSession, scan: np.ndarray, P: int) -> dict[str, float]:
    mcl = NdtMcl(ndt_map, MclConfig(init="pose"), np.random.default_rng(0))
    cells = mcl.voxeliser.cells(scan, np.random.default_rng(0), mcl.cfg.score.max_scan_cells)
    sc = scan_soa(cells.means, cells.covs, 0.3, 0.03)
    smap = ScoreMap.from_level(ndt_map.fine)
    rng = np.random.default_rng(2)
    G = session.T_map_base[0]
    from common.geometry import euler_to_matrix

    R = G[:3, :3] @ euler_to_matrix(rng.normal(0, 0.02, P), rng.normal(0, 0.02, P), rng.normal(0, 0.1, P))
    t = G[:3, 3] + rng.normal(0, 0.5, (P, 3)) * [1, 1, 0.1]
    d1, d2 = d2d_constants(smap.resolution)
    R32 = np.ascontiguousarray(R, np.float32)
    t32 = np.ascontiguousarray(t - smap.origin, np.float32)
    inv = np.float32(1.0 / smap.resolution)
    out = np.zeros(P)
    res: dict[str, float] = {"kernel_particles": P, "kernel_cells": sc.shape[1]}
    args = (R32, t32, sc, smap.grid, smap.dims, smap.offset, inv, smap.mc, d1, d2, out)
    res["numba_vectorised_1thread_ms"] = best_ms(lambda: score_kernel(*args))
    ref = out.copy()
    prev = nb.get_num_threads()
    nb.set_num_threads(min(2, nb.config.NUMBA_NUM_THREADS))
    res["numba_vectorised_2threads_ms"] = best_ms(lambda: score_kernel_parallel(*args))
    nb.set_num_threads(prev)
    res["floor_gathers_ms"] = best_ms(lambda: gather_floor(R32, t32, sc, smap.grid, smap.dims, smap.offset, inv,
                                                           smap.mc, out))
    # scalar numba: AoS float32 cells (the extra variance folded into the scan covariances' diagonal)
    cov_s = np.ascontiguousarray(sc[3:9].T)
    cov_s[:, [0, 3, 5]] += sc[9][:, None]
    mu_s = np.ascontiguousarray(sc[0:3].T)
    mu_m = np.ascontiguousarray(smap.mc[0:3].T)
    cov_m = np.ascontiguousarray(smap.mc[3:9].T)
    out_s = np.zeros(P)
    res["numba_scalar_ms"] = best_ms(lambda: scalar_kernel(R32, t32, mu_s, cov_s, smap.grid, smap.dims, inv, mu_m,
                                                           cov_m, d1, d2, out_s))
    res["max_rel_diff_scalar_vs_vectorised"] = float(np.max(np.abs(out_s - ref)) / np.max(np.abs(ref)))
    out_np = numpy_score(R32, t32, sc, smap, d1, d2, np, smap.grid.astype(np.int64), smap.mc)
    res["numpy_ms"] = best_ms(lambda: numpy_score(R32, t32, sc, smap, d1, d2, np, smap.grid.astype(np.int64),
                                                  smap.mc), 3)
    res["max_rel_diff_numpy_vs_vectorised"] = float(np.max(np.abs(out_np - ref)) / np.max(np.abs(ref)))
    try:
        import torch

        tg = torch.from_numpy(smap.grid.astype(np.int64))
        tmc = torch.from_numpy(smap.mc)
        targs = (torch.from_numpy(R32), torch.from_numpy(t32), torch.from_numpy(sc), smap, d1, d2, torch, tg, tmc)
        th = torch.get_num_threads()
        torch.set_num_threads(1)
        with torch.no_grad():
            res["torch_1thread_ms"] = best_ms(lambda: numpy_score(*targs), 3)
            torch.set_num_threads(max(th, 2))
            res["torch_2threads_ms"] = best_ms(lambda: numpy_score(*targs), 3)
            out_t = numpy_score(*targs).numpy()
        torch.set_num_threads(th)
        res["max_rel_diff_torch_vs_vectorised"] = float(np.max(np.abs(out_t - ref)) / np.max(np.abs(ref)))
    except ImportError:  # pragma: no cover
        pass
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="/tmp/hyloc_bench_mcl", help="cache folder for the simulated data")
    ap.add_argument("--updates", type=int, default=60, help="updates per particle count (after 10 warm-up)")
    ap.add_argument("--counts", type=int, nargs="+", default=[250, 500, 1000, 2000])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    nb.set_num_threads(min(2, nb.config.NUMBA_NUM_THREADS))
    root, map_path = make_data(Path(args.data))
    ndt_map = NdtMap.load(map_path)
    session = NcltSession.open(root, TEST)
    n_scans = min(len(session), args.updates + 10)
    scans = [session.scan(i).points_base for i in range(n_scans)]
    pts = float(np.mean([len(s) for s in scans]))
    fig: dict[str, object] = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "map_cells": len(ndt_map.fine), "map_resolution_m": ndt_map.fine.resolution,
        "scan_points_mean": pts, "paper_ms": PAPER_MS, "target_ms": TARGET_MS}
    print(f"map: {len(ndt_map.fine)} cells at {ndt_map.fine.resolution:g} m; scans: {pts:.0f} points on average")
    updates = {}
    for P in args.counts:
        r = bench_updates(ndt_map, session, scans, P, args.updates + 10, 10)
        updates[str(P)] = r
        parts = ", ".join(f"{ph} {r[ph + '_ms']:.2f}" for ph in PHASES)
        print(f"{P:5d} particles: update {r['total_ms']:6.2f} ms  ({parts}; {r['scan_cells']:.0f} scan cells)"
              f"  paper/this = {PAPER_MS / r['total_ms']:.1f}x")
    fig["updates"] = updates
    k = bench_kernels(ndt_map, session, scans[0], 1000)
    fig["kernels_1000"] = k
    base = k["numba_vectorised_1thread_ms"]
    print(f"likelihood kernel, 1000 particles x {k['kernel_cells']} scan cells:")
    for name in ("numba_vectorised_1thread_ms", "numba_vectorised_2threads_ms", "floor_gathers_ms",
                 "numba_scalar_ms", "numpy_ms", "torch_1thread_ms", "torch_2threads_ms"):
        if name in k:
            print(f"  {name[:-3]:30s} {k[name]:8.2f} ms   ({k[name] / base:5.2f}x the kernel used)")
    u1000 = updates.get("1000")
    if u1000:
        fig["update_1000_ms"] = u1000["total_ms"]
        fig["speedup_vs_paper_1000"] = PAPER_MS / u1000["total_ms"]
        print(f"1000 particles: {u1000['total_ms']:.2f} ms per update = {PAPER_MS / u1000['total_ms']:.1f}x faster "
              f"than the paper's {PAPER_MS:g} ms; target {TARGET_MS:g} ms: "
              f"{'met' if u1000['total_ms'] <= TARGET_MS else 'NOT met'}")
    if args.json:
        print(json.dumps(fig))
    return 0


if __name__ == "__main__":
    sys.exit(main())
