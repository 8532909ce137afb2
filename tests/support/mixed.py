"""A deterministic stream of mixed hyloc messages (1 MB point clouds among them), used by the
publisher process and by the tests that check what was recorded."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from common import topics
from common.geometry import Pose, euler_to_matrix, make_transform
from common.messages import Message, Odometry, PointCloud, PoseSeed, PoseStamped, SeedComponent

CLOUD_POINTS = 75_000  # 14 bytes a point: ~1.05 MB payload


def _pose(rng: np.random.Generator) -> Pose:
    R = euler_to_matrix(*rng.uniform(-0.2, 0.2, 2), rng.uniform(-3, 3))
    return Pose.from_matrix(make_transform(R, rng.uniform(-100, 100, 3)))


def mixed_messages(n: int, seed: int = 0, robot: str = topics.DEFAULT_ROBOT,
                   cloud_every: int = 10) -> Iterator[tuple[str, Message]]:
    """(key, message) pairs: a 1 MB PointCloud every `cloud_every`-th message, else odometry,
    ground truth and seeds (half of them multimodal: three components). Deterministic for (n, seed); seq is
    left to the publisher."""
    rng = np.random.default_rng(seed)
    t = 1_326_000_000_000_000_000
    for i in range(n):
        t += 10_000_000
        if i % cloud_every == 0:
            pts = rng.normal(0, 20, (CLOUD_POINTS, 3)).astype(np.float32)
            yield topics.key(topics.LIDAR_POINTS, robot), PointCloud(
                stamp_ns=t, points=pts, intensity=rng.integers(0, 256, CLOUD_POINTS, dtype=np.uint8),
                ring=rng.integers(0, 32, CLOUD_POINTS, dtype=np.uint8))
        elif i % 3 == 0:
            yield topics.key(topics.GROUND_TRUTH, robot), PoseStamped(stamp_ns=t, T_map_base=_pose(rng))
        elif i % 3 == 1:
            cov = np.diag(rng.uniform(0.01, 1, 6))
            yield topics.key(topics.ODOM, robot), Odometry(stamp_ns=t, T_odom_base=_pose(rng), covariance=cov)
        elif i % 2 == 0:
            p = _pose(rng)
            yield topics.key(topics.GP_SEED, robot), PoseSeed(
                stamp_ns=t, source_stamp_ns=t, position=p.position, position_cov=np.eye(3) * 4.0,
                quaternion=p.quaternion, orientation_cov=np.diag([0.0225, 0.0225, 0.25]),
                world_id="test-world", latency_ms=12.5)
        else:  # a multimodal seed (PoseSeed version 2 with several components)
            comps = [SeedComponent(float(w), p.position, np.diag(rng.uniform(0.5, 9.0, 3)), p.quaternion,
                                   np.diag([0.0225, 0.0225, 0.25]))
                     for w, p in zip(rng.uniform(0.1, 1.0, 3), (_pose(rng) for _ in range(3)), strict=True)]
            yield topics.key(topics.GP_SEED, robot), PoseSeed.from_components(
                stamp_ns=t, source_stamp_ns=t, components=comps, world_id="test-world", latency_ms=12.5)


def expected_payloads(n: int, seed: int = 0, robot: str = topics.DEFAULT_ROBOT) -> dict[str, list[bytes]]:
    """What a publisher of `mixed_messages` sends, per key, with its per-key seq counters."""
    from dataclasses import replace
    out: dict[str, list[bytes]] = {}
    for k, msg in mixed_messages(n, seed, robot):
        lst = out.setdefault(k, [])
        lst.append(replace(msg, seq=len(lst)).encode())
    return out
