"""A small NCLT session written with common.nclt's writers (no simulator): a straight drive with
random points, for replayer tests that must not depend on the ray-caster."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common import nclt


def write_session(root: Path, date: str = "2012-02-12", n_scans: int = 20, seed: int = 0) -> Path:
    """n_scans at 5 Hz, ground truth and odometry at 100 Hz, NED, moving 1 m/s north."""
    rng = np.random.default_rng(seed)
    paths = nclt.session_paths(root, date)
    assert paths.ground_truth and paths.odometry_mu_100hz and paths.odometry_cov_100hz and paths.velodyne_sync
    u0 = 1_328_000_000_000_000
    u_gt = u0 + np.arange(0, (n_scans + 2) * 200_000, 10_000, dtype=np.int64)  # 100 Hz, covers the scans
    t = (u_gt - u0) / 1e6
    xyzrph = np.zeros((len(u_gt), 6))
    xyzrph[:, 0] = t  # north at 1 m/s
    xyzrph[:, 5] = 0.1 * np.sin(t)
    nclt.write_groundtruth_csv(paths.ground_truth, u_gt, xyzrph)
    odom = xyzrph.copy()
    odom[:, 0] *= 1.02  # 2 % scale drift
    nclt.write_odometry_mu_100hz(paths.odometry_mu_100hz, u_gt, odom)
    nclt.write_odometry_cov_100hz(paths.odometry_cov_100hz, u_gt, np.repeat(np.eye(6)[None] * 1e-3, len(u_gt), 0))
    for i in range(n_scans):
        u = u0 + 100_000 + i * 200_000 + 3_333  # never on a ground-truth sample
        n = 2000 + i
        pts = rng.uniform(-50, 50, (n, 3))
        nclt.write_velodyne_sync(paths.velodyne_sync / f"{u}.bin", pts, rng.integers(0, 256, n, dtype=np.uint8),
                                 rng.integers(0, 32, n, dtype=np.uint8))
    return root
