"""Where particles come from: seeds (System 1's pose distribution or a fixed covariance around its mean),
a given pose, and the paper's uniform baseline over the explored training positions.

Orientation noise is applied in the body frame of the seed orientation: R = R_seed · Rz Ry Rx(δ) with
δ = (roll, pitch, yaw) ~ N(0, orientation_cov) — for a ground robot this is "yaw around the seed's
heading, small tilts".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, make_transform, quat_to_matrix
from common.ndt_cells import voxel_stats

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class PosePrior:
    """System 1's pose prior (what seed particles are drawn from; not a random seed): a pose distribution in
    `map` for the scan with stamp `source_stamp_ns` (the fields of the bus's PoseSeed): position (3,) m,
    position_cov (3, 3) m², quaternion (4,) x, y, z, w, orientation_cov (3, 3) rad² over roll, pitch, yaw.

    A multimodal prior (PoseSeed version 2) also has `weights` (K,) summing to 1 and the K components'
    `positions` (K, 3), `position_covs` (K, 3, 3), `quaternions` (K, 4), `orientation_covs` (K, 3, 3), the
    top-level fields being the heaviest component's (`PosePrior.mixture` builds one). Unimodal: K = 1."""

    position: F64
    position_cov: F64
    quaternion: F64
    orientation_cov: F64
    source_stamp_ns: int
    weights: F64 | None = None
    positions: F64 | None = None
    position_covs: F64 | None = None
    quaternions: F64 | None = None
    orientation_covs: F64 | None = None

    def __post_init__(self) -> None:
        for name, shape in (("position", (3,)), ("position_cov", (3, 3)), ("quaternion", (4,)),
                            ("orientation_cov", (3, 3))):
            a = np.asarray(getattr(self, name), np.float64)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"PosePrior.{name}: expected finite {shape}, found {a.shape}")
            object.__setattr__(self, name, a)
        if np.linalg.norm(self.quaternion) < 1e-9:
            raise ValueError("PosePrior.quaternion: zero quaternion")
        if self.weights is None:
            object.__setattr__(self, "weights", np.ones(1))
            for name, top in (("positions", self.position), ("position_covs", self.position_cov),
                              ("quaternions", self.quaternion), ("orientation_covs", self.orientation_cov)):
                object.__setattr__(self, name, top[None].copy())
            return
        w = np.asarray(self.weights, np.float64)
        k = len(w)
        if w.ndim != 1 or k == 0 or not np.all(np.isfinite(w)) or np.any(w <= 0) or abs(w.sum() - 1) > 1e-6:
            raise ValueError(f"PosePrior.weights: expected K > 0 positive weights summing to 1, found {w}")
        object.__setattr__(self, "weights", w)
        shapes: tuple[tuple[str, tuple[int, ...]], ...] = (
            ("positions", (k, 3)), ("position_covs", (k, 3, 3)), ("quaternions", (k, 4)),
            ("orientation_covs", (k, 3, 3)))
        for name, want in shapes:
            a = np.asarray(getattr(self, name), np.float64)
            if a.shape != want or not np.all(np.isfinite(a)):
                raise ValueError(f"PosePrior.{name}: expected finite {want}, found {a.shape}")
            object.__setattr__(self, name, a)

    @property
    def n_components(self) -> int:
        assert self.weights is not None
        return len(self.weights)

    @property
    def T_map_base(self) -> F64:
        return make_transform(quat_to_matrix(self.quaternion), self.position)

    @staticmethod
    def mixture(weights: F64, positions: F64, position_covs: F64, quaternions: F64, orientation_covs: F64,
                source_stamp_ns: int) -> PosePrior:
        """A K-component prior; the top-level fields are the heaviest component's (the first of equals)."""
        w = np.asarray(weights, np.float64)
        h = int(np.argmax(w))
        return PosePrior(np.asarray(positions)[h], np.asarray(position_covs)[h], np.asarray(quaternions)[h],
                         np.asarray(orientation_covs)[h], int(source_stamp_ns), w, positions, position_covs,
                         quaternions, orientation_covs)

    @staticmethod
    def of_components(components: Sequence[Any], source_stamp_ns: int,
                      orientation_cov: F64 | None = None) -> PosePrior:
        """The mixture of K weighted components: objects with weight, position, position_cov, quaternion and
        orientation_cov (a PoseSeed's SeedComponent), or without the last when `orientation_cov` (3, 3) is
        given for all (System 1's Component)."""
        c = list(components)
        oc = (np.stack([x.orientation_cov for x in c]) if orientation_cov is None
              else np.repeat(np.asarray(orientation_cov, np.float64)[None], len(c), axis=0))
        return PosePrior.mixture(np.array([x.weight for x in c]), np.stack([x.position for x in c]),
                                 np.stack([x.position_cov for x in c]), np.stack([x.quaternion for x in c]), oc,
                                 source_stamp_ns)

    @staticmethod
    def from_pose(T_map_base: F64, position_cov: F64, orientation_cov: F64, source_stamp_ns: int) -> PosePrior:
        from common.geometry import matrix_to_quat

        T = np.asarray(T_map_base, float)
        return PosePrior(T[:3, 3].copy(), np.asarray(position_cov, float), matrix_to_quat(T[:3, :3]),
                    np.asarray(orientation_cov, float), int(source_stamp_ns))


def _cholesky_psd(C: F64) -> F64:
    """Cholesky factor of a symmetric PSD 3x3 (through its eigen-decomposition, so singular is fine)."""
    C = 0.5 * (np.asarray(C, float) + np.asarray(C, float).T)
    w, V = np.linalg.eigh(C)
    return V * np.sqrt(np.clip(w, 0.0, None))


def sample_gaussian(mean_T: F64, position_cov: F64, orientation_cov: F64, n: int,
                    rng: np.random.Generator) -> tuple[F64, F64]:
    """n particles (R (n, 3, 3), t (n, 3)) around pose mean_T (4, 4): t ~ N(mean, position_cov),
    R = R_mean · R(δ), δ ~ N(0, orientation_cov) over roll, pitch, yaw."""
    Lp = _cholesky_psd(position_cov)
    Lo = _cholesky_psd(orientation_cov)
    z = rng.standard_normal((n, 6))
    t = mean_T[:3, 3] + z[:, :3] @ Lp.T
    d = z[:, 3:] @ Lo.T
    R = mean_T[:3, :3] @ euler_to_matrix(d[:, 0], d[:, 1], d[:, 2])
    return R, t


def sample_seed(prior: PosePrior, n: int, rng: np.random.Generator, position_cov: F64 | None = None,
                orientation_cov: F64 | None = None) -> tuple[F64, F64]:
    """n seed particles from a pose prior, with its own covariances (`gp` mode) or the given ones (`fixed`).
    A multimodal prior's n are shared among its components by a multinomial draw on their weights, each
    component's drawn around its own mean (with its own covariances in `gp` mode), so every plausible place
    gets particles in the same update; a unimodal prior draws exactly as before (no extra random numbers)."""
    if prior.n_components == 1:
        pc = prior.position_cov if position_cov is None else position_cov
        oc = prior.orientation_cov if orientation_cov is None else orientation_cov
        return sample_gaussian(prior.T_map_base, pc, oc, n, rng)
    assert prior.weights is not None and prior.positions is not None and prior.quaternions is not None
    assert prior.position_covs is not None and prior.orientation_covs is not None
    counts = rng.multinomial(n, prior.weights)
    Rs, ts = [], []
    for k in np.flatnonzero(counts):
        T = make_transform(quat_to_matrix(prior.quaternions[k]), prior.positions[k])
        pc = prior.position_covs[k] if position_cov is None else position_cov
        oc = prior.orientation_covs[k] if orientation_cov is None else orientation_cov
        R, t = sample_gaussian(T, pc, oc, int(counts[k]), rng)
        Rs.append(R)
        ts.append(t)
    if not Rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.concatenate(Rs), np.concatenate(ts)


def uniform_positions(explored: F64, step: float = 0.2, half: int = 1) -> F64:
    """The paper's uniform baseline positions: around every explored position a (2h+1)³ grid at `step` m
    (h = 1: 3×3×3 at 0.2 m), then a voxel filter at `step` m that replaces the points of each voxel by
    their centroid (PCL VoxelGrid semantics). Returns (K, 3)."""
    e = np.asarray(explored, np.float64).reshape(-1, 3)
    if len(e) == 0:
        raise ValueError("uniform_positions: no explored position")
    g = np.arange(-half, half + 1) * step
    offsets = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = (e[:, None, :] + offsets[None]).reshape(-1, 3)
    _, ijk, cnt, s, _, _ = voxel_stats(pts, np.eye(3), np.zeros(3), float(step), 0.0, np.inf)
    return ijk * step + s / cnt[:, None]


def uniform_particles(explored: F64, step: float = 0.2, half: int = 1, n_yaws: int = 8) -> tuple[F64, F64]:
    """uniform_positions × n_yaws evenly spaced yaws (k·2π/n_yaws), zero roll and pitch: (R, t)."""
    pos = uniform_positions(explored, step, half)
    yaws = np.arange(n_yaws, dtype=np.float64) * (2.0 * np.pi / n_yaws)
    t = np.repeat(pos, n_yaws, axis=0)
    R = np.tile(euler_to_matrix(0.0, 0.0, yaws), (len(pos), 1, 1))
    return R, t
