"""A tiny seeded synthetic world for the GP tests, and the augmentation's pose bookkeeping.

World: vertical poles and wall segments as point columns over a 120 x 120 m square (z up); a route
drives a closed loop through it; BEVs come from the real renderer (services.bev.render.render_bev)
of the world points within range, in base_link. Small enough to train a tiny network in seconds.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numpy.typing import NDArray

from services.bev.config import BevConfig
from services.bev.render import render_bev
from services.gp.augment import crop_rotate, moved_pose
from services.gp.config import BackboneConfig, GpTrainConfig, ModelConfig
from services.gp.dataset import FrameSet

BEV = BevConfig(size_m=40.0, resolution_m=1.0, z_min_m=-1.0, z_max_m=7.0, min_range_m=0.0, max_range_m=30.0)


def world_points(seed: int = 0, size_m: float = 120.0) -> NDArray[np.float32]:
    """(N, 3) map-frame points: poles (columns of points) of random height and short walls."""
    rng = np.random.default_rng(seed)
    pts = []
    density = (size_m / 120.0) ** 2  # the same structures per square metre in any size of world
    for _ in range(int(260 * density)):
        x, y = rng.uniform(0, size_m, 2)
        z = np.arange(0.0, rng.uniform(0.5, 6.5), 0.5)
        pts.append(np.column_stack([np.full_like(z, x), np.full_like(z, y), z]))
    for _ in range(int(40 * density)):
        x, y = rng.uniform(0, size_m, 2)
        a = rng.uniform(0, math.pi)
        length, h = rng.uniform(3, 10), rng.uniform(1, 4)
        s = np.arange(0.0, length, 0.4)
        for level in np.arange(0.0, h, 0.5):
            pts.append(np.column_stack([x + s * math.cos(a), y + s * math.sin(a), np.full_like(s, level)]))
    return np.concatenate(pts).astype(np.float32)


def pose(x: float, y: float, yaw: float) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[0, 3], T[1, 3] = x, y
    return T


def render_at(world: NDArray[np.float32], T_map_base: NDArray[np.float64], cfg: BevConfig = BEV) -> NDArray[np.uint8]:
    """The BEV a robot at T_map_base sees of the world (all points, no occlusion)."""
    Tinv = np.linalg.inv(T_map_base)
    p = world.astype(np.float64) @ Tinv[:3, :3].T + Tinv[:3, 3]
    return render_bev(p.astype(np.float32), cfg)


def route_poses(n: int = 360, centre: float = 60.0, radius: float = 35.0, session_shift: float = 0.0
                ) -> NDArray[np.float64]:
    """A closed loop (a squashed circle), heading along the path; (n, 4, 4)."""
    t = np.linspace(0, 2 * math.pi, n, endpoint=False) + session_shift
    x = centre + radius * np.cos(t)
    y = centre + 0.6 * radius * np.sin(t)
    yaw = np.arctan2(0.6 * np.cos(t), -np.sin(t))
    return np.stack([pose(float(a), float(b), float(c)) for a, b, c in zip(x, y, yaw, strict=True)])


def frames_at(world: NDArray[np.float32], T: NDArray[np.float64], session: int = 0) -> FrameSet:
    imgs = np.stack([render_at(world, t) for t in T])
    n = len(T)
    return FrameSet(imgs, T, np.arange(n, dtype=np.int64) * 200_000_000, np.full(n, session, np.int64),
                    np.arange(n, dtype=np.int64), [f"2012-01-0{session + 1}"], BEV.resolution_m)


def tiny_config(**over: object) -> GpTrainConfig:
    """A network of a few thousand parameters on 32 x 32 crops of the 40 x 40 px synthetic BEV."""
    model = ModelConfig(backbone=BackboneConfig(stem_width=8, stem_kernel=3, stem_pool=False, widths=[8, 16, 32],
                                                blocks=[1, 1, 1], norm_groups=4),
                        context_layers=1, context_width=16, pool=2, mlp=[64], feature_dim=8, inducing_points=32,
                        input_pool=1)  # 32 px crops: no room to pool
    data: dict[str, object] = dict(model=model, crop_px=32, max_rotation_deg=20.0, batch_size=16, val_every=10,
                stage1={"epochs": 12, "lr": 3e-3}, stage2={"epochs": 6, "lr": 2e-2},
                seed=0)
    data.update(over)
    return GpTrainConfig.model_validate(data)


def test_crop_and_turn_show_the_moved_robot() -> None:
    """A crop off centre, turned by phi, equals the BEV rendered at T @ [Rz(phi) | offset] (nearly every pixel)."""
    world = world_points(1)
    T = pose(60.0, 55.0, 0.7)
    full = render_at(world, T, BevConfig(size_m=80.0, resolution_m=1.0, z_min_m=-1.0, z_max_m=7.0,
                                         min_range_m=0.0, max_range_m=60.0))
    for offset, angle in [((0.0, 0.0), 0.0), ((5.0, -7.0), 0.0), ((-3.0, 4.0), 0.6), ((0.0, 0.0), -2.5)]:
        got = crop_rotate(full, 1.0, 40, offset, angle)
        want = render_at(world, moved_pose(T, offset, angle))
        agree = float(np.mean((got > 0) == (want > 0)))
        # exact for whole-pixel shifts; a turn resamples (nearest) so a few boundary pixels differ
        if angle == 0.0:
            assert np.array_equal(got, want), f"offset {offset}: crop differs from the render at the moved pose"
        else:
            assert agree > 0.93, f"offset {offset} angle {angle}: occupancy agrees on only {agree:.3f} of pixels"


def test_tiny_config_is_tiny() -> None:
    from services.gp.model import PoseNet
    n = sum(p.numel() for p in PoseNet(tiny_config().model).parameters())
    assert n < 60_000, f"the test network has {n} parameters (expected a tiny one)"
    torch.manual_seed(0)
