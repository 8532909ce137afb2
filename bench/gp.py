"""Benchmark System 1's input path (and, later, its inference): one section per function, figures in one dict.

Sections:
- bev: the BEV update per scan (services.bev.core.BevAccumulator: crop the new scan, move the window by one
  relative motion and render, fused) on simulated HDL-32E scans (~60k points, `hyloc sim --preset tiny` at the
  real 0.16° azimuth step, as bench/mcl.py makes them), for the `small` and `paper` presets, against
  baselines in the same run: (a) from scratch as training renders a frame: crop the new scan, move the k
  cropped scans by their own T_base_cur⁻¹·T_odom_base_i with numpy, concatenate, render
  (services.bev.core.render_window); (b) the same from scratch but fused in one numba pass (k matrices, no
  state). Single thread (numba threads 1). Target: <= 5 ms per scan. Also the window kernels alone on a
  full window: the accumulator's two passes over coordinate rows (move, vectorised; render) against one
  fused pass over (N, 3) points (move and render together: what the accumulator was first).
- gp: System 1 inference per frame, batch 1, one thread, against the backbone alone (bench_gp_inference).
- gp_serve: what `hyloc gp serve` computes per BEV (SeedPredictor.predict on a full `small` BEV: centre crop,
  network + GP, the seed's float64 fields; then also the PoseSeed encoded) against PoseNet.predict on the
  crop alone, same network, same run (bench_seed_serving).

    .venv/bin/python bench/gp.py [--data DIR] [--updates 60] [--json] [--png bench/bev_examples.png]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one thread everywhere, the baselines' BLAS included

import numba as nb  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine_info import machine  # noqa: E402
from common.geometry import invert_transform  # noqa: E402
from common.nclt import NcltSession  # noqa: E402
from services.bev.config import BevConfig, Preset  # noqa: E402
from services.bev.core import BevAccumulator, crop_scan, render_window  # noqa: E402
from services.bev.render import Grid, move_kernel, render_slots_kernel, splat  # noqa: E402

TARGET_MS = 5.0
SESSION = "2012-02-12"
MCL_CACHE = Path("/tmp/hyloc_bench_mcl")  # bench/mcl.py's simulated data, reused when present


def session_scans(root: Path, n: int) -> tuple[list[np.ndarray], list[np.ndarray], list[int]]:
    """n consecutive scans (points in base_link), T_odom_base and stamps of the simulated test session;
    simulated once into `root` unless bench/mcl.py's cache already holds the session."""
    if (MCL_CACHE / ".complete").exists() and (MCL_CACHE / SESSION).is_dir():
        root = MCL_CACHE
    elif not (root / ".complete").exists():
        root.mkdir(parents=True, exist_ok=True)
        cfg = root / "sim_config.json"
        cfg.write_text(json.dumps({"lidar": {"azimuth_step_deg": 0.16},
                                   "route": {"scans_per_session": [max(n, 20), max(n, 20)]}}))
        subprocess.run([sys.executable, "-m", "services.sim", "--preset", "tiny", "--out", str(root),
                        "--config", str(cfg), "--no-progress", "--sessions", SESSION], check=True)
        (root / ".complete").write_text("ok\n")
    s = NcltSession.open(root, SESSION)
    n = min(n, len(s))
    return ([s.scan(i).points_base for i in range(n)], [s.T_odom_base[i] for i in range(n)],
            [int(s.stamps_ns[i]) for i in range(n)])


@nb.njit(cache=True)
def _fused_from_scratch(points: np.ndarray, offsets: np.ndarray, T: np.ndarray, half: float, inv: float, n: int,
                        zmin: float, zmax: float, zscale: float, image: np.ndarray) -> None:  # pragma: no cover
    """Baseline (b): every stored scan moved by its own (3, 4) transform and rendered, one pass, no state."""
    for s in range(offsets.shape[0] - 1):
        for i in range(offsets[s], offsets[s + 1]):
            x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
            px = np.float32(T[s, 0, 0] * x + T[s, 0, 1] * y + T[s, 0, 2] * z + T[s, 0, 3])
            py = np.float32(T[s, 1, 0] * x + T[s, 1, 1] * y + T[s, 1, 2] * z + T[s, 1, 3])
            pz = np.float32(T[s, 2, 0] * x + T[s, 2, 1] * y + T[s, 2, 2] * z + T[s, 2, 3])
            splat(np.float64(px), np.float64(py), np.float64(pz), half, inv, n, zmin, zmax, zscale, image)


def fused_from_scratch(cropped: list[np.ndarray], poses: list[np.ndarray], T_cur: np.ndarray,
                       cfg: BevConfig) -> np.ndarray:
    g = Grid.of(cfg)
    T_inv = invert_transform(T_cur)
    T = np.stack([(T_inv @ P)[:3] for P in poses])
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in cropped])]).astype(np.int64)
    image = np.zeros((g.pixels, g.pixels), np.uint8)
    _fused_from_scratch(np.concatenate(cropped), offsets, T, g.half_m, g.inv_res, g.pixels, g.z_min_m, g.z_max_m,
                        g.z_scale, image)
    return image


@nb.njit(cache=True)
def _fused_aos_kernel(buf: np.ndarray, counts: np.ndarray, R: np.ndarray, t: np.ndarray, half: float, inv: float,
                      n: int, zmin: float, zmax: float, zscale: float, image: np.ndarray) -> None:  # pragma: no cover
    """One pass over (k, cap, 3) points: move each in place by (R, t) and render it."""
    for s in range(buf.shape[0]):
        pts = buf[s]
        for i in range(counts[s]):
            x, y, z = np.float64(pts[i, 0]), np.float64(pts[i, 1]), np.float64(pts[i, 2])
            px = np.float32(R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0])
            py = np.float32(R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1])
            pz = np.float32(R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2])
            pts[i, 0], pts[i, 1], pts[i, 2] = px, py, pz
            splat(np.float64(px), np.float64(py), np.float64(pz), half, inv, n, zmin, zmax, zscale, image)


def _best_cpu_ms(fn: Any, repeat: int = 9) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        c0 = time.thread_time()
        fn()
        ts.append(time.thread_time() - c0)
    return 1e3 * min(ts)


def bench_window_kernels(cropped: list[np.ndarray], cfg: BevConfig) -> dict[str, float]:
    """Best-of thread CPU time of moving (identity motion: same work) and rendering one full window."""
    g = Grid.of(cfg)
    k, cap = len(cropped), max(len(c) for c in cropped)
    counts = np.array([len(c) for c in cropped], np.int64)
    aos = np.zeros((k, cap, 3), np.float32)
    for i, c in enumerate(cropped):
        aos[i, : len(c)] = c
    soa = np.ascontiguousarray(aos.transpose(2, 0, 1))
    R, t = np.eye(3), np.zeros(3)
    img = np.zeros((g.pixels, g.pixels), np.uint8)
    consts = (g.half_m, g.inv_res, g.pixels, g.z_min_m, g.z_max_m, g.z_scale, img)
    out = {
        "soa_move_ms": _best_cpu_ms(lambda: move_kernel(soa[0], soa[1], soa[2], counts, -1, R, t)),
        "soa_render_ms": _best_cpu_ms(lambda: render_slots_kernel(soa[0], soa[1], soa[2], counts, *consts)),
        "fused_aos_one_pass_ms": _best_cpu_ms(lambda: _fused_aos_kernel(aos, counts, R, t, *consts)),
    }
    out["soa_two_passes_ms"] = out["soa_move_ms"] + out["soa_render_ms"]
    out["speedup_two_passes_vs_fused"] = out["fused_aos_one_pass_ms"] / out["soa_two_passes_ms"]
    return out


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "min_ms": float(a.min())}


def bench_bev(scans: list[np.ndarray], poses: list[np.ndarray], stamps: list[int], preset: Preset,
              updates: int) -> dict[str, Any]:
    """Per-scan update time of the accumulator and of the two from-scratch baselines, same scans, same run."""
    cfg = BevConfig(preset=preset)
    k = cfg.k
    n = min(len(scans), updates + k)
    acc = BevAccumulator(cfg)
    acc.warm_up()
    fused_from_scratch([crop_scan(scans[0], cfg)], poses[:1], poses[0], cfg)  # compile outside the timing
    # each method in its own loop over the same scans, so one does not evict the other's data from the caches
    inc: list[float] = []
    inc_cpu: list[float] = []
    images = []
    for i in range(n):
        c0, t0 = time.thread_time(), time.perf_counter()
        res = acc.update(stamps[i], scans[i], poses[i])
        t1, c1 = time.perf_counter(), time.thread_time()
        images.append(res.image)
        if i >= k:  # a full window from here on
            inc.append(1e3 * (t1 - t0))
            inc_cpu.append(1e3 * (c1 - c0))
    numpy_base: list[float] = []
    fused_base: list[float] = []
    cropped: list[np.ndarray] = []
    diff_px = occupied = 0
    for i in range(n):
        t1 = time.perf_counter()
        cropped.append(crop_scan(scans[i], cfg))
        t2 = time.perf_counter()
        ref = render_window(cropped[-k:], poses[max(0, i - k + 1):i + 1], poses[i], cfg)
        t3 = time.perf_counter()
        if i >= k:
            numpy_base.append(1e3 * (t3 - t1))
            diff_px += int(np.count_nonzero(images[i] != ref))
            occupied += int(np.count_nonzero(ref))
    cropped = []
    for i in range(n):
        t1 = time.perf_counter()
        cropped.append(crop_scan(scans[i], cfg))
        fused = fused_from_scratch(cropped[-k:], poses[max(0, i - k + 1):i + 1], poses[i], cfg)
        t2 = time.perf_counter()
        if i >= k:
            fused_base.append(1e3 * (t2 - t1))
            assert np.count_nonzero(fused != images[i]) <= 1e-3 * fused.size
    window_pts = sum(len(c) for c in cropped[-k:])
    out: dict[str, Any] = {
        "pixels": cfg.pixels, "resolution_m": cfg.resolution_m, "k": k, "updates": len(inc),
        "scan_points_mean": float(np.mean([len(s) for s in scans[:n]])), "window_points": window_pts,
        "incremental": _stats(inc), "incremental_thread_cpu": _stats(inc_cpu),
        "from_scratch_numpy": _stats(numpy_base), "from_scratch_fused": _stats(fused_base),
        "pixels_differing_vs_from_scratch": diff_px / max(occupied, 1),
    }
    out["speedup_vs_numpy"] = out["from_scratch_numpy"]["median_ms"] / out["incremental"]["median_ms"]
    out["speedup_vs_fused"] = out["from_scratch_fused"]["median_ms"] / out["incremental"]["median_ms"]
    # the target is on compute (thread CPU time, as DESIGN §7 counts localisation time): on a shared machine
    # wall time also holds the time this thread waited for a core; both are reported
    out["target_met"] = out["incremental_thread_cpu"]["median_ms"] <= TARGET_MS
    out["target_met_wall"] = out["incremental"]["median_ms"] <= TARGET_MS
    out["window_kernels_cpu"] = bench_window_kernels(cropped[-k:], cfg)
    return out


def bev_examples_png(scans: list[np.ndarray], poses: list[np.ndarray], stamps: list[int], path: Path,
                     frames: tuple[int, ...] = (9, 40, 80, 120)) -> None:
    """A few BEVs of the simulated session (paper and small presets) in one figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = tuple(f for f in frames if f < len(scans))
    fig, axes = plt.subplots(2, len(frames), figsize=(3.2 * len(frames), 6.6), squeeze=False)
    presets: tuple[Preset, ...] = ("paper", "small")
    for row, preset in enumerate(presets):
        cfg = BevConfig(preset=preset)
        acc = BevAccumulator(cfg)
        want = set(frames)
        for i in range(max(frames) + 1):
            res = acc.update(stamps[i], scans[i], poses[i])
            if i in want:
                ax = axes[row][frames.index(i)]
                ax.imshow(res.image, cmap="inferno", vmin=0, vmax=255, interpolation="nearest")
                ax.set_title(f"{preset}: scan {i}, {res.n_scans} scans\n{cfg.pixels}x{cfg.pixels} px at "
                             f"{cfg.resolution_m:g} m", fontsize=8)
                c = cfg.pixels / 2
                ax.plot([c], [c], marker="^", color="cyan", markersize=5)  # the robot, forward is up
                ax.set_xticks([])
                ax.set_yticks([])
    fig.suptitle(f"BEV height images of simulated session {SESSION} (forward up, left left; 0 = black)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def bench_gp_inference(model_path: str | None, frames: int = 100) -> dict[str, Any]:
    """System 1 inference per frame: batch 1, one torch thread, the `small` preset's centre crop (uint8).

    Full = backbone + context stack + MLP + both branches + the SVGP's predictive mean/variance
    (eval, fast_pred_var); baseline in the same run = the backbone alone on the same crop. With no
    --model, a fresh `small` network whose GP starts from random features (inference cost does not depend
    on the weights' values). Thread CPU time and wall clock, median / p90 over `frames` calls.
    """
    import torch

    from services.gp.config import preset
    from services.gp.model import PoseNet
    from services.gp.train import load_model

    torch.set_num_threads(1)
    torch.manual_seed(0)
    if model_path:
        net, meta = load_model(model_path)
        crop = int(meta["config"]["crop_px"])
    else:
        cfg = preset("small")
        net, crop = PoseNet(cfg.model), cfg.crop_px
        with torch.no_grad():
            net.init_gp(net.features(torch.randint(0, 255, (cfg.model.inducing_points, 1, crop, crop),
                                                    dtype=torch.uint8))[0])
        net.stage = 2
    net.eval()
    img = torch.randint(0, 255, (1, 1, crop, crop), dtype=torch.uint8)
    img[img < 200] = 0  # BEVs are mostly empty

    def timed(fn: Any) -> dict[str, float]:
        for _ in range(5):
            fn()
        cpu, wall = [], []
        for _ in range(frames):
            c0, w0 = time.thread_time(), time.perf_counter()
            fn()
            cpu.append((time.thread_time() - c0) * 1e3)
            wall.append((time.perf_counter() - w0) * 1e3)
        return {"cpu_median_ms": float(np.median(cpu)), "cpu_p90_ms": float(np.percentile(cpu, 90)),
                "wall_median_ms": float(np.median(wall)), "wall_p90_ms": float(np.percentile(wall, 90))}

    x = img.float() / 255.0
    with torch.no_grad():
        full = timed(lambda: net.predict(img))
        backbone = timed(lambda: net.backbone(x))
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        net.features(img)
    return {"model": model_path or "fresh small preset", "crop_px": crop, "torch_threads": 1,
            "inducing_points": int(net.cfg.inducing_points), "mflop_network": fc.get_total_flops() / 1e6,
            "parameters": int(sum(p.numel() for p in net.parameters())), "full": full, "backbone_only": backbone,
            "full_over_backbone": full["cpu_median_ms"] / max(backbone["cpu_median_ms"], 1e-9),
            "target_ms": 10.0, "target_met": full["cpu_median_ms"] <= 10.0}


def bench_seed_serving(frames: int = 100, n_places: int = 22039) -> dict[str, Any]:
    """The serve node's per-BEV compute (its latency_ms) against the bare model call, one torch thread.

    A fresh `small` network (stage 2, GP at random features) wrapped in services.gp.serve.SeedPredictor
    with the checkpoint metadata training writes; input a 200 x 200 BEV of the `small` preset, ~20 %
    occupied. Thread CPU median / p90 over `frames` calls each (the three interleaved), after 5 warm-up rounds.
    """
    import torch
    from threadpoolctl import threadpool_limits

    from common.messages import PoseSeed
    from services.gp.config import preset
    from services.gp.model import PoseNet
    from services.gp.serve import SeedPredictor, model_input

    torch.set_num_threads(1)
    threadpool_limits(1, user_api="blas")  # as gp serve does: thread CPU time would miss a BLAS pool's threads
    torch.manual_seed(0)
    cfg = preset("small")
    bev_cfg = BevConfig.from_preset("small")
    net = PoseNet(cfg.model)
    with torch.no_grad():
        net.init_gp(net.features(torch.randint(0, 255, (cfg.model.inducing_points, 1, cfg.crop_px, cfg.crop_px),
                                                dtype=torch.uint8))[0])
    net.stage = 2
    meta = {"world_id": "bench:0", "config": cfg.model_dump(mode="json"),
            "bev_config": json.loads(bev_cfg.model_dump_json()), "complete": True}
    sp = SeedPredictor(net, meta, "fresh small preset")
    rng = np.random.default_rng(0)
    # the multimodal path (issue 12) on a place bank of the campus model's size: 3 196 frames x its feature dim
    from services.gp.multimodal import MultimodalConfig, PlaceBank, yaw_quaternions

    n_bank = 3196
    yaw = rng.uniform(-np.pi, np.pi, n_bank)
    bank = PlaceBank(rng.normal(size=(n_bank, net.cfg.feature_dim)).astype(np.float32),
                     rng.uniform(-400, 400, (n_bank, 3)) * [1, 1, 0],
                     yaw_quaternions(yaw))
    sp_multi = SeedPredictor(net, meta, "fresh small preset", multimodal=MultimodalConfig(), bank=bank)
    # verified (the bank with the polar descriptors `hyloc gp bank` stores: 20 rings x 60 sectors per frame)
    polar = np.where(rng.random((n_bank, 20, 60)) < 0.5, rng.integers(1, 256, (n_bank, 20, 60)), 0).astype(np.uint8)
    bank_polar = PlaceBank(bank.features, bank.positions, bank.quaternions, polar, 50.0)
    sp_verified = SeedPredictor(net, meta, "fresh small preset", multimodal=MultimodalConfig(), bank=bank_polar)
    # with map places (services/gp/map_places.py), by default the campus's count (22 039 since the fifteenth
    # session's reachable open ground; 13 418 before), each matched every seed
    from services.gp.map_places import MapPlaces

    place_polar = np.where(rng.random((n_places, 20, 60)) < 0.5, rng.integers(1, 256, (n_places, 20, 60)),
                           0).astype(np.uint8)
    bank_places = PlaceBank(bank.features, bank.positions, bank.quaternions, polar, 50.0,
                            MapPlaces(rng.uniform(-400, 400, (n_places, 3)) * [1, 1, 0], place_polar))
    sp_places = SeedPredictor(net, meta, "fresh small preset", multimodal=MultimodalConfig(), bank=bank_places)
    sp_verified_turned = SeedPredictor(net, meta, "fresh small preset",
                                       multimodal=MultimodalConfig(verified_turned_query=True), bank=bank_polar)
    sp_multi_plain = SeedPredictor(net, meta, "fresh small preset",
                                   multimodal=MultimodalConfig(turned_query=False), bank=bank)
    image = np.where(rng.random((bev_cfg.pixels, bev_cfg.pixels)) < 0.2,
                     rng.integers(1, 256, (bev_cfg.pixels, bev_cfg.pixels)), 0).astype(np.uint8)
    geo = {"resolution_m": bev_cfg.resolution_m, "size_m": bev_cfg.size_m, "z_min_m": bev_cfg.z_min_m,
           "z_max_m": bev_cfg.z_max_m}
    crop = model_input(image[None], sp.crop_px)

    def seed_and_encode() -> bytes:
        return sp.predict(image, source_stamp_ns=1, **geo).message(1.0).encode()

    def seed() -> object:
        return sp.predict(image, source_stamp_ns=1, **geo)

    calls = {"model_predict": lambda: net.predict(crop), "seed_predictor": seed,
             "seed_predictor_and_encode": seed_and_encode,
             "multimodal": lambda: sp_multi.predict(image, source_stamp_ns=1, **geo),
             "multimodal_and_encode": lambda: sp_multi.predict(image, source_stamp_ns=1, **geo).message(1.0).encode(),
             "multimodal_without_turned_query": lambda: sp_multi_plain.predict(image, source_stamp_ns=1, **geo),
             "multimodal_verified_and_encode":
                 lambda: sp_verified.predict(image, source_stamp_ns=1, **geo).message(1.0).encode(),
             "multimodal_verified_with_turned_query_and_encode":
                 lambda: sp_verified_turned.predict(image, source_stamp_ns=1, **geo).message(1.0).encode(),
             "multimodal_verified_map_places_and_encode":
                 lambda: sp_places.predict(image, source_stamp_ns=1, **geo).message(1.0).encode()}
    cpu: dict[str, list[float]] = {k: [] for k in calls}
    for i in range(frames + 5):  # interleaved, so load changes on the shared machine hit them all alike
        for k, fn in calls.items():
            c0 = time.thread_time()
            fn()
            if i >= 5:
                cpu[k].append((time.thread_time() - c0) * 1e3)
    st = {k: {"cpu_median_ms": float(np.median(v)), "cpu_p90_ms": float(np.percentile(v, 90))} for k, v in cpu.items()}
    model_only, serve, serve_encode = st["model_predict"], st["seed_predictor"], st["seed_predictor_and_encode"]
    assert PoseSeed.decode(seed_and_encode()).world_id == "bench:0"
    return {"bev_px": bev_cfg.pixels, "crop_px": sp.crop_px, "torch_threads": 1, "model_predict": model_only,
            "seed_predictor": serve, "seed_predictor_and_encode": serve_encode,
            "overhead_ms": serve["cpu_median_ms"] - model_only["cpu_median_ms"],
            "target_ms": 10.0, "target_met": serve["cpu_median_ms"] <= 10.0,
            "multimodal": st["multimodal"], "multimodal_and_encode": st["multimodal_and_encode"],
            "multimodal_without_turned_query": st["multimodal_without_turned_query"], "bank_frames": n_bank,
            "multimodal_over_unimodal": st["multimodal"]["cpu_median_ms"] / max(serve["cpu_median_ms"], 1e-9),
            "multimodal_target_met": st["multimodal_and_encode"]["cpu_median_ms"] <= 10.0,
            "multimodal_verified_and_encode": st["multimodal_verified_and_encode"],
            "verified_target_met": st["multimodal_verified_and_encode"]["cpu_median_ms"] <= 10.0,
            "multimodal_verified_with_turned_query_and_encode": st["multimodal_verified_with_turned_query_and_encode"],
            "multimodal_verified_map_places_and_encode": st["multimodal_verified_map_places_and_encode"],
            "map_places": n_places,
            "map_places_target_met": st["multimodal_verified_map_places_and_encode"]["cpu_median_ms"] <= 10.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="/tmp/hyloc_bench_gp", help="cache folder for the simulated session")
    ap.add_argument("--updates", type=int, default=60, help="timed updates per preset (after k to fill the window)")
    ap.add_argument("--png", metavar="FILE", help="also save example BEVs to FILE (e.g. bench/bev_examples.png)")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object last")
    ap.add_argument("--model", help="GP model for the inference section (default: a fresh small network)")
    ap.add_argument("--gp-frames", type=int, default=100, help="timed GP inference calls")
    ap.add_argument("--map-places", type=int, default=22039, help="random map places every verified seed matches "
                    "(default: the campus's count)")
    args = ap.parse_args()
    nb.set_num_threads(1)
    figures: dict[str, Any] = {"machine": machine("numpy", "numba"), "target_ms": TARGET_MS, "numba_threads": 1}
    scans, poses, stamps = session_scans(Path(args.data), max(args.updates + 10, 121 if args.png else 0))
    bev: dict[str, Any] = {}
    for preset in ("small", "paper"):
        r = bench_bev(scans, poses, stamps, preset, args.updates)
        bev[preset] = r
        print(f"bev {preset:5s} {r['pixels']}x{r['pixels']} k={r['k']} ({r['window_points']} window points): "
              f"incremental {r['incremental']['median_ms']:.2f} ms (p90 {r['incremental']['p90_ms']:.2f}, "
              f"thread CPU {r['incremental_thread_cpu']['median_ms']:.2f}), "
              f"from scratch numpy {r['from_scratch_numpy']['median_ms']:.2f} ms "
              f"({r['speedup_vs_numpy']:.1f}x), fused {r['from_scratch_fused']['median_ms']:.2f} ms "
              f"({r['speedup_vs_fused']:.2f}x); target {TARGET_MS:g} ms CPU {'met' if r['target_met'] else 'NOT met'} "
              f"(wall {'met' if r['target_met_wall'] else 'NOT met'}); "
              f"pixels differing {r['pixels_differing_vs_from_scratch']:.2e}")
        w = r["window_kernels_cpu"]
        print(f"    window kernels (best thread CPU): move {w['soa_move_ms']:.2f} + render {w['soa_render_ms']:.2f} ms "
              f"vs one fused pass over (N, 3) {w['fused_aos_one_pass_ms']:.2f} ms "
              f"({w['speedup_two_passes_vs_fused']:.2f}x)")
    figures["bev"] = bev
    g = figures["gp"] = bench_gp_inference(args.model, args.gp_frames)
    print(f"gp inference, batch 1, 1 thread ({g['mflop_network']:.0f} MFLOP, {g['crop_px']} px): "
          f"{g['full']['cpu_median_ms']:.2f} ms CPU median (p90 {g['full']['cpu_p90_ms']:.2f}, wall "
          f"{g['full']['wall_median_ms']:.2f}), backbone alone {g['backbone_only']['cpu_median_ms']:.2f} ms "
          f"({g['full_over_backbone']:.2f}x); target 10 ms {'met' if g['target_met'] else 'NOT met'}")
    sv = figures["gp_serve"] = bench_seed_serving(args.gp_frames, args.map_places)
    print(f"gp serve per BEV ({sv['bev_px']} px -> {sv['crop_px']} px crop): SeedPredictor "
          f"{sv['seed_predictor']['cpu_median_ms']:.2f} ms CPU median (p90 {sv['seed_predictor']['cpu_p90_ms']:.2f}), "
          f"+ PoseSeed encode {sv['seed_predictor_and_encode']['cpu_median_ms']:.2f} ms, model.predict alone "
          f"{sv['model_predict']['cpu_median_ms']:.2f} ms (overhead {sv['overhead_ms']:.3f} ms)")
    print(f"gp serve multimodal ({sv['bank_frames']}-frame bank, K 5, turned query): "
          f"{sv['multimodal']['cpu_median_ms']:.2f} ms CPU median (p90 {sv['multimodal']['cpu_p90_ms']:.2f}), "
          f"+ encode {sv['multimodal_and_encode']['cpu_median_ms']:.2f} ms, without the turned query "
          f"{sv['multimodal_without_turned_query']['cpu_median_ms']:.2f} ms; "
          f"{sv['multimodal_over_unimodal']:.2f}x the unimodal seed; target 10 ms "
          f"{'met' if sv['multimodal_target_met'] else 'NOT met'}")
    print(f"gp serve multimodal, verified (polar descriptors of the bank's frames, services/gp/polar.py) + encode: "
          f"{sv['multimodal_verified_and_encode']['cpu_median_ms']:.2f} ms CPU median "
          f"(p90 {sv['multimodal_verified_and_encode']['cpu_p90_ms']:.2f}); target 10 ms "
          f"{'met' if sv['verified_target_met'] else 'NOT met'}; with the turned query too (verified_turned_query) "
          f"{sv['multimodal_verified_with_turned_query_and_encode']['cpu_median_ms']:.2f} ms")
    mp = sv["multimodal_verified_map_places_and_encode"]
    print(f"gp serve multimodal, verified, with {sv['map_places']} map places (services/gp/map_places.py, every one "
          f"matched) + encode: {mp['cpu_median_ms']:.2f} ms CPU median (p90 {mp['cpu_p90_ms']:.2f}); target 10 ms "
          f"{'met' if sv['map_places_target_met'] else 'NOT met'}")
    if args.png:
        bev_examples_png(scans, poses, stamps, Path(args.png))
        print(f"wrote {args.png}")
    if args.json:
        print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
