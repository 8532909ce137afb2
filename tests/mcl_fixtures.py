"""Shared fixtures of the mcl tests: a small synthetic 3D world ray-cast as an HDL-32E, and the `tiny`
simulated NCLT session (generated once per test session by `hyloc sim`, when it is installed).

The synthetic world exists so the filter core can be tested without any other service: a ground plane,
yawed boxes (buildings), poles and walls, a closed driving loop through them, scans ray-cast with open3d
at the loop's poses (base_link, REP-103: x forward, y left, z up; lidar 0.96 m above base_link),
and odometry with drift.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from common.geometry import euler_to_matrix, invert_transform, make_transform

#: HDL-32E elevations, degrees (bottom to top).
HDL32_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_HEIGHT_M = 0.96


def _box_mesh(size: tuple[float, float, float], centre: tuple[float, float, float], yaw: float):
    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate(-np.asarray(size) / 2.0)
    m.rotate(euler_to_matrix(0.0, 0.0, yaw), center=(0.0, 0.0, 0.0))
    m.translate(np.asarray(centre))
    return m


def _cylinder_mesh(radius: float, height: float, xy: tuple[float, float]):
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=12)
    m.translate((xy[0], xy[1], height / 2.0))
    return m


def loop_xy(theta: np.ndarray, radius: float) -> np.ndarray:
    """The driving loop: a wobbly closed curve, (..., 2) points at parameter theta (rad)."""
    r = radius * (1.0 + 0.18 * np.sin(2 * theta) + 0.08 * np.cos(3 * theta))
    return np.stack([r * np.cos(theta), r * np.sin(theta)], axis=-1)


@dataclass
class SynthWorld:
    """A ray-castable world; `scan(T_map_base)` returns HDL-32E points in base_link (float32)."""

    scene: o3d.t.geometry.RaycastingScene
    radius: float
    az_step_deg: float = 0.4
    max_range: float = 80.0
    range_noise_m: float = 0.01

    def scan(self, T_map_base: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        el = np.deg2rad(HDL32_ELEVATIONS_DEG)
        az = np.deg2rad(np.arange(0.0, 360.0, self.az_step_deg)) + rng.uniform(0, np.deg2rad(self.az_step_deg))
        E, A = np.meshgrid(el, az, indexing="ij")
        d_lidar = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
        T_map_lidar = T_map_base @ make_transform(np.eye(3), np.array([0.0, 0.0, LIDAR_HEIGHT_M]))
        d_map = d_lidar @ T_map_lidar[:3, :3].T
        o_map = np.broadcast_to(T_map_lidar[:3, 3], d_map.shape)
        rays = np.concatenate([o_map, d_map], axis=1).astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(hit) & (hit < self.max_range) & (hit > 0.5)
        r = hit[ok] + rng.normal(0.0, self.range_noise_m, ok.sum())
        p_lidar = d_lidar[ok] * r[:, None]
        p_base = p_lidar + np.array([0.0, 0.0, LIDAR_HEIGHT_M])
        return p_base.astype(np.float32)


def make_world(seed: int = 0, radius: float = 30.0, n_boxes: int = 28, n_poles: int = 40) -> SynthWorld:
    """A world around the driving loop of `radius` m: buildings and poles kept 4 m clear of the road."""
    rng = np.random.default_rng(seed)
    meshes = [_box_mesh((200.0, 200.0, 1.0), (0.0, 0.0, -0.5), 0.0)]  # ground, top at z = 0
    road = loop_xy(np.linspace(0, 2 * np.pi, 720), radius)

    def clear(xy: np.ndarray, margin: float) -> bool:
        return bool(np.min(np.linalg.norm(road - xy, axis=1)) > margin)

    placed = 0
    while placed < n_boxes:
        xy = rng.uniform(-1.9 * radius, 1.9 * radius, 2)
        size = (rng.uniform(3, 14), rng.uniform(3, 14), rng.uniform(2.5, 12))
        if not clear(xy, 4.0 + 0.5 * float(np.hypot(size[0], size[1]))):
            continue
        meshes.append(_box_mesh(size, (xy[0], xy[1], size[2] / 2), rng.uniform(0, np.pi)))
        placed += 1
    placed = 0
    while placed < n_poles:
        xy = rng.uniform(-1.9 * radius, 1.9 * radius, 2)
        if not clear(xy, 2.0):
            continue
        meshes.append(_cylinder_mesh(rng.uniform(0.1, 0.4), rng.uniform(3, 9), (xy[0], xy[1])))
        placed += 1
    for _ in range(6):  # low walls / fences
        xy = rng.uniform(-1.9 * radius, 1.9 * radius, 2)
        if clear(xy, 8.0):
            meshes.append(_box_mesh((rng.uniform(6, 20), 0.3, rng.uniform(1, 2.5)), (xy[0], xy[1], 0.9),
                                    rng.uniform(0, np.pi)))
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return SynthWorld(scene=scene, radius=radius)


def loop_poses(world: SynthWorld, n: int, step_m: float = 0.3, start_theta: float = 0.0,
               direction: float = 1.0, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) T_map_base along the loop, `step_m` apart, heading along the road, with small roll and
    pitch wobble (the platform pitches and rolls)."""
    rng = np.random.default_rng(seed)
    th = np.linspace(0, 2 * np.pi, 20001)
    xy = loop_xy(th, world.radius)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    L = s[-1]
    s0 = np.interp(start_theta % (2 * np.pi), th, s)
    sq = (s0 + direction * step_m * np.arange(n)) % L
    x = np.interp(sq, s, xy[:, 0])
    y = np.interp(sq, s, xy[:, 1])
    xa = np.interp((sq + direction * 0.5) % L, s, xy[:, 0])
    ya = np.interp((sq + direction * 0.5) % L, s, xy[:, 1])
    yaw = np.arctan2(ya - y, xa - x)
    k = np.arange(n)
    roll = 0.02 * np.sin(0.21 * k + rng.uniform(0, 6)) + 0.005 * rng.standard_normal(n)
    pitch = 0.02 * np.sin(0.17 * k + rng.uniform(0, 6)) + 0.005 * rng.standard_normal(n)
    z = np.zeros(n) + 0.02 * rng.standard_normal(n)
    return make_transform(euler_to_matrix(roll, pitch, yaw), np.stack([x, y, z], axis=1))


def drifting_odometry(T_map_base: np.ndarray, rng: np.random.Generator, scale_err: float = 0.02,
                      yaw_bias_per_m: float = 0.004, trans_noise: float = 0.01,
                      yaw_noise: float = 0.002) -> np.ndarray:
    """(n, 4, 4) T_odom_base from ground truth with scale error, yaw bias and per-step noise."""
    n = len(T_map_base)
    out = np.empty_like(T_map_base)
    out[0] = np.eye(4)
    for k in range(1, n):
        d = invert_transform(T_map_base[k - 1]) @ T_map_base[k]
        dist = float(np.linalg.norm(d[:3, 3]))
        t = d[:3, 3] * (1 + scale_err) + rng.normal(0, trans_noise, 3) * [1, 1, 0.2]
        dyaw = yaw_bias_per_m * dist + rng.normal(0, yaw_noise)
        R = d[:3, :3] @ euler_to_matrix(0.0, 0.0, dyaw)
        out[k] = out[k - 1] @ make_transform(R, t)
    return out


@dataclass
class SynthRun:
    """One drive through the world: ground truth, odometry and scans (base_link, float32)."""

    T_map_base: np.ndarray
    T_odom_base: np.ndarray
    scans: list[np.ndarray]
    stamps_ns: np.ndarray


def make_run(world: SynthWorld, n: int, seed: int, start_theta: float = 0.0, direction: float = 1.0,
             step_m: float = 0.3) -> SynthRun:
    rng = np.random.default_rng(seed)
    T = loop_poses(world, n, step_m=step_m, start_theta=start_theta, direction=direction, seed=seed)
    odom = drifting_odometry(T, rng)
    scans = [world.scan(T[k], rng) for k in range(n)]
    stamps = 1_300_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 200_000_000
    return SynthRun(T, odom, scans, stamps)


# ---------------------------------------------------------------------- the tiny simulated dataset

#: The `tiny` world with sessions long enough for 140-update attempts (the preset's own are 20-40 scans).
SIM_CONFIG = {"route": {"scans_per_session": [300, 300]}}
SIM_TRAIN = ("2012-01-08", "2012-01-15", "2012-01-22", "2012-02-02")
SIM_TEST = ("2012-02-12", "2012-04-29")


@dataclass
class TinySim:
    """The simulated NCLT root, a split file over its sessions and the NDT map built from it."""

    root: Path
    split: Path
    map_path: Path


def make_tiny_sim(base: Path) -> TinySim:
    """`hyloc sim --preset tiny` (4 training and 2 test sessions of 300 scans) and `hyloc map build`,
    once per test session (a marker file makes a second call free)."""
    from services.map.__main__ import main as map_main

    root = base / "nclt"
    split = base / "split.json"
    map_path = base / "tiny_map.npz"
    if not (base / ".complete").exists():
        base.mkdir(parents=True, exist_ok=True)
        cfg = base / "sim_config.json"
        cfg.write_text(json.dumps(SIM_CONFIG))
        subprocess.run([sys.executable, "-m", "services.sim", "--preset", "tiny", "--out", str(root), "--config",
                        str(cfg), "--no-progress", "--sessions", *SIM_TRAIN, *SIM_TEST],
                       check=True, capture_output=True, timeout=600)
        split.write_text(json.dumps({"name": "tiny-mcl", "train": list(SIM_TRAIN), "test": list(SIM_TEST)}))
        rc = map_main(["build", "--data", str(root), "--split", str(split), "-o", str(map_path), "--no-progress"])
        assert rc == 0
        (base / ".complete").write_text("ok\n")
    return TinySim(root, split, map_path)


def sim_available() -> bool:
    """Whether `hyloc sim` is installed (the end-to-end tests need it)."""
    try:
        import services.sim.__main__  # noqa: F401
    except ImportError:
        return False
    return True
