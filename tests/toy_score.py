"""A toy score over poses with known peaks, shared by the look-alike and the refinement tests: it stands for a
scan's D2D score over the map (services.mcl.ndt_score), widened by the cells' smoothing as that one is."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.geometry import euler_to_matrix, make_transform, matrix_to_euler
from services.mcl.ndt_score import scan_soa

F64 = NDArray[np.float64]


def peaks_score(peaks: list[tuple[float, float, float, float]]):  # type: ignore[no-untyped-def]
    """A toy score over poses: the highest of Gaussian bumps (x, y, yaw, height) of width 0.4 m / 3° widened by
    the cells' smoothing (row 9 of the soa: a variance, as in the D2D score), like a scan's score over the map."""

    def score(R: F64, t: F64, soa: NDArray[np.float32], n: int) -> F64:
        v = float(np.mean(soa[9, :n]))
        yaw = matrix_to_euler(R)[:, 2]
        out = np.zeros(len(t))
        for x, y, a, h in peaks:
            d2 = ((t[:, 0] - x) ** 2 + (t[:, 1] - y) ** 2 + (t[:, 2] / 0.5) ** 2) / (0.16 + v)
            da = np.angle(np.exp(1j * (yaw - a))) / np.radians(3.0 + np.degrees(np.sqrt(v)))
            out = np.maximum(out, h * np.exp(-0.5 * (d2 + da**2)))
        return out

    return score


def tilted(score, roll: float = 0.0, pitch: float = 0.0, width: float = np.radians(0.2)):  # type: ignore[no-untyped-def]
    """The score times a Gaussian in the attitude's roll and pitch about (roll, pitch) rad of this width: a scan's
    far cells and the ground plane make the real score as sharp in them (tenths of a degree)."""

    def f(R: F64, t: F64, soa: NDArray[np.float32], n: int) -> F64:
        e = matrix_to_euler(R)
        return score(R, t, soa, n) * np.exp(-0.5 * (((e[:, 0] - roll) ** 2 + (e[:, 1] - pitch) ** 2) / width**2))

    return f


def cells(n: int = 200, smoothing: float = 0.05) -> NDArray[np.float32]:
    """n scan cells (10, n) in the kernel layout, spread over ±30 m, with this translation smoothing."""
    rng = np.random.default_rng(0)
    covs = np.tile([0.1, 0.0, 0.0, 0.1, 0.0, 0.1], (n, 1))
    return scan_soa(rng.uniform(-30, 30, (n, 3)), covs, smoothing, 0.0)


def lock_at(x: float, y: float, yaw: float) -> F64:
    """The pose (4, 4) at x, y (m) on the ground, heading yaw (rad)."""
    return make_transform(euler_to_matrix(0.0, 0.0, yaw), np.array([x, y, 0.0]))


