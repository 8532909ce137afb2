"""The BEV accumulator (DESIGN §7 bev): the last k scans superimposed in the current base_link by
odometry, rendered as one height image per scan. Pure: no bus, no files, no clock.

Storage is one preallocated float32 buffer of coordinate rows, (3, k, capacity): a slot per scan, used
as a ring. A new scan is cropped once (`crop_scan`'s rule) into the slot of the oldest, and the rest of
the window is re-expressed by ONE relative motion T_base_cur⁻¹·T_base_prev, in place, then rendered.
Because the window is moved step by step in float32, it drifts from a from-scratch render by float32
rounding (≈ 1e-5 m after 10 steps at 60 m): see tests/test_bev_core.py for the bound.

An odometry gap (> max_gap_s), a jump (relative translation > max_jump_m), a non-finite pose or a time
jump backwards (a stamp more than max_gap_s before the previous scan's: a restarted clock or replay)
resets the window to the new scan alone, and the result says why.

Bad input (issue 11; counted on the accumulator, see BevCounters):
- a scan stamped the same as the previous one (a duplicate) or at most max_gap_s before it (out of order)
  is rejected with StaleScanError: the window is not touched (superimposing it would draw the past into the
  present frame; resetting for it would throw away k good scans);
- non-finite points are never drawn (the crop drops them) and are counted;
- an empty scan (no points, or none left after the crop) takes its slot like any scan, so the window still
  covers the last k scan times, and the image of the others is rendered; it is counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.errors import HylocError
from common.geometry import invert_transform
from services.bev.config import BevConfig
from services.bev.render import (
    Grid,
    check_points,
    crop_kernel,
    crop_scan,
    move_kernel,
    render_bev,
    render_slots_kernel,
    render_window,
)

__all__ = ["BevAccumulator", "BevCounters", "BevResult", "StaleScanError", "crop_scan", "render_bev", "render_window"]


class StaleScanError(HylocError):
    """A scan whose stamp is not after the previous scan's (a duplicate, or out of order): rejected, the
    window untouched."""


@dataclass
class BevCounters:
    """Bad input seen by one accumulator: scans rejected as stale (duplicate or out of order), scans with no
    point kept, non-finite points dropped, time jumps backwards (window resets)."""

    stale_scans: int = 0
    empty_scans: int = 0
    nonfinite_points: int = 0
    time_jumps_back: int = 0


@dataclass(frozen=True, eq=False)
class BevResult:
    """One rendered window: image (H, W) u8; n_scans in it; source_stamp_ns the newest scan's;
    window_reset when older scans were dropped for an odometry gap/jump, with reset_reason saying which."""

    image: NDArray[np.uint8]
    n_scans: int
    source_stamp_ns: int
    window_reset: bool = False
    reset_reason: str = ""


class BevAccumulator:
    """Feed scans in stamp order with `update`; each returns the image of the newest k."""

    def __init__(self, cfg: BevConfig, capacity: int = 0) -> None:
        self.cfg = cfg
        self._grid = Grid.of(cfg)
        self._buf = np.zeros((3, cfg.k, max(capacity, 0)), np.float32)  # x, y, z rows of every slot
        self._counts = np.zeros(cfg.k, np.int64)
        self._used = np.zeros(cfg.k, np.bool_)  # a slot holds a scan (which may have cropped to 0 points)
        self._newest = -1  # slot of the newest scan
        self._last_stamp_ns: int | None = None
        self._last_T: NDArray[np.float64] | None = None
        self.resets = 0
        self.counters = BevCounters()

    @property
    def n_scans(self) -> int:
        return int(np.count_nonzero(self._used))

    def warm_up(self) -> None:
        """Load (or compile) the kernels now, so the first scan is not late; the window stays as it is."""
        g = self._grid
        rows = np.zeros((3, 1, 0), np.float32)
        counts = np.zeros(1, np.int64)
        crop_kernel(np.zeros((0, 3), np.float32), g.r2_min, g.r2_max, rows[0, 0], rows[1, 0], rows[2, 0])
        move_kernel(rows[0], rows[1], rows[2], counts, -1, np.eye(3), np.zeros(3))
        render_slots_kernel(rows[0], rows[1], rows[2], counts, g.half_m, g.inv_res, g.pixels, g.z_min_m,
                             g.z_max_m, g.z_scale, np.zeros((g.pixels, g.pixels), np.uint8))

    def clear(self) -> None:
        """Forget the window (the next scan starts a new one, not reported as a reset)."""
        self._counts[:] = 0
        self._used[:] = False
        self._newest = -1
        self._last_stamp_ns = None
        self._last_T = None

    def window(self) -> tuple[list[NDArray[np.float32]], list[int]]:
        """The stored scans (each (N_i, 3) f4 in the current base_link), oldest first, and their slots."""
        k = self.cfg.k
        slots = [(self._newest + 1 + i) % k for i in range(k)]
        slots = [s for s in slots if self._used[s]]
        return [np.ascontiguousarray(self._buf[:, s, : self._counts[s]].T) for s in slots], slots

    def _reset_reason(self, stamp_ns: int, T: NDArray[np.float64]) -> tuple[str, NDArray[np.float64] | None]:
        """('' and T_base_cur⁻¹·T_base_prev) to move the window, or (why, None) to reset it."""
        if self._last_stamp_ns is None or self._last_T is None:
            return "", None
        dt_s = (stamp_ns - self._last_stamp_ns) * 1e-9
        if dt_s < -self.cfg.max_gap_s:
            self.counters.time_jumps_back += 1
            return f"time jump backwards of {-dt_s:.3f} s > max_gap_s {self.cfg.max_gap_s:g}", None
        if dt_s <= 0:
            self.counters.stale_scans += 1
            kind = "duplicate" if dt_s == 0 else "out of order"
            raise StaleScanError(f"scan {stamp_ns}: {kind}, not after the previous scan's {self._last_stamp_ns} "
                                 f"(expected a later stamp; rejected, the window kept)")
        if not np.all(np.isfinite(T)):
            return "non-finite odometry pose", None
        if dt_s > self.cfg.max_gap_s:
            return f"odometry gap of {dt_s:.3f} s between scans > max_gap_s {self.cfg.max_gap_s:g}", None
        T_rel = invert_transform(T) @ self._last_T
        if not np.all(np.isfinite(T_rel)):
            return "non-finite relative motion", None
        jump = float(np.linalg.norm(T_rel[:3, 3]))
        if jump > self.cfg.max_jump_m:
            return f"odometry jump of {jump:.2f} m between scans > max_jump_m {self.cfg.max_jump_m:g}", None
        return "", T_rel

    def _ensure_capacity(self, n: int) -> None:
        if n <= self._buf.shape[2]:
            return
        grown = np.zeros((3, self.cfg.k, max(n + n // 4, 1024)), np.float32)
        grown[:, :, : self._buf.shape[2]] = self._buf
        self._buf = grown

    def update(self, stamp_ns: int, points_base: np.ndarray, T_odom_base: np.ndarray) -> BevResult:
        """Add one scan: points (N, 3) f4 in base_link at stamp_ns (int ns), T_odom_base (4, 4) at that
        stamp. Returns the image of the newest k scans in this scan's base_link. StaleScanError (the window
        untouched) for a stamp not after the previous scan's but within max_gap_s of it."""
        pts = check_points(points_base, "BevAccumulator.update")
        T = np.asarray(T_odom_base, np.float64)
        if T.shape != (4, 4):
            raise HylocError(f"BevAccumulator.update: expected T_odom_base of shape (4, 4), found {T.shape}")
        stamp_ns = int(stamp_ns)
        reason, T_rel = self._reset_reason(stamp_ns, T)
        if reason:
            self._counts[:] = 0
            self._used[:] = False
            self.resets += 1
        k = self.cfg.k
        slot = (self._newest + 1) % k  # the oldest scan's slot (or a free one)
        self._counts[slot] = 0
        self._ensure_capacity(pts.shape[0])
        g = self._grid
        X, Y, Z = self._buf
        self._counts[slot] = crop_kernel(pts, g.r2_min, g.r2_max, X[slot], Y[slot], Z[slot])
        if self._counts[slot] == 0:
            self.counters.empty_scans += 1
            if pts.shape[0]:  # a scan of points all out of range or non-finite: count the non-finite ones
                self.counters.nonfinite_points += int(pts.shape[0] - np.count_nonzero(np.isfinite(pts).all(axis=1)))
        elif self._counts[slot] < pts.shape[0]:  # only then can any be non-finite (the crop drops them)
            self.counters.nonfinite_points += int(pts.shape[0] - np.count_nonzero(np.isfinite(pts).all(axis=1)))
        self._used[slot] = True
        self._newest = slot
        if T_rel is not None:
            move_kernel(X, Y, Z, self._counts, slot, np.ascontiguousarray(T_rel[:3, :3]),
                         np.ascontiguousarray(T_rel[:3, 3]))
        image = np.zeros((g.pixels, g.pixels), np.uint8)
        render_slots_kernel(X, Y, Z, self._counts, g.half_m, g.inv_res, g.pixels, g.z_min_m, g.z_max_m, g.z_scale,
                             image)
        self._last_stamp_ns, self._last_T = stamp_ns, T
        return BevResult(image=image, n_scans=self.n_scans, source_stamp_ns=stamp_ns, window_reset=bool(reason),
                         reset_reason=reason)
