"""Building the NDT map (pure: no files, no bus, no wall clock): per-voxel sufficient statistics of every
level, merged scan by scan into one hash table per level, then finalised into NDT cells (see
common.ndt_cells for the numerics, common.ndt_map for the artifact and its file). The adapter that reads
the training sessions and writes the file is `__main__` (`hyloc map build|info`).
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np
from numpy.typing import NDArray

from common.errors import MapError
from common.ndt_cells import finalise_stats, grow_stats, hash_slot, rehash, table_shift, voxel_stats
from common.ndt_map import NdtLevel, NdtMap, NdtMapConfig

F64 = NDArray[np.float64]


@nb.njit(cache=True)
def _merge(table, shift, gkeys, gijk, gcnt, gs, gss, m, keys, ijk, cnt, s, ss):  # pragma: no cover
    """Add per-scan voxel statistics into the global table. Returns the new number of cells, or -1 (and
    changes nothing) when the new voxels would not fit: the caller grows the arrays and merges again."""
    cap = gkeys.shape[0]
    mask = table.shape[0] - 1
    # count the new keys first so a merge either completes or changes nothing
    new = 0
    for k in range(keys.shape[0]):
        slot = hash_slot(keys[k], shift, mask)
        while True:
            c = table[slot]
            if c < 0:
                new += 1
                break
            if gkeys[c] == keys[k]:
                break
            slot = (slot + 1) & mask
    if m + new > cap:
        return -1
    for k in range(keys.shape[0]):
        key = keys[k]
        slot = hash_slot(key, shift, mask)
        while True:
            c = table[slot]
            if c < 0:
                c = m
                table[slot] = c
                gkeys[c] = key
                gijk[c, 0] = ijk[k, 0]
                gijk[c, 1] = ijk[k, 1]
                gijk[c, 2] = ijk[k, 2]
                m += 1
                break
            if gkeys[c] == key:
                break
            slot = (slot + 1) & mask
        gcnt[c] += cnt[k]
        for j in range(3):
            gs[c, j] += s[k, j]
        for j in range(6):
            gss[c, j] += ss[k, j]
    return m


class _LevelAccumulator:
    """Per-voxel sufficient statistics of one map level, merged scan by scan (memory ~ 88 B per voxel)."""

    def __init__(self, resolution: float, max_cells: int) -> None:
        self.resolution = resolution
        self.max_cells = max_cells
        self.m = 0
        cap = 1 << 16
        self.keys = np.empty(cap, np.int64)
        self.ijk = np.empty((cap, 3), np.int64)
        self.cnt = np.zeros(cap, np.int64)
        self.s = np.zeros((cap, 3))
        self.ss = np.zeros((cap, 6))
        self.table = np.full(4 * cap, -1, np.int64)

    def add(self, points_base: NDArray[np.floating], T_map_base: F64, min_range: float, max_range: float) -> None:
        keys, ijk, cnt, s, ss, _ = voxel_stats(points_base, np.ascontiguousarray(T_map_base[:3, :3]),
                                               np.ascontiguousarray(T_map_base[:3, 3]), self.resolution,
                                               min_range, max_range)
        while True:
            m = _merge(self.table, table_shift(self.table.shape[0]), self.keys, self.ijk, self.cnt, self.s,
                       self.ss, self.m, keys, ijk, cnt, s, ss)
            if m >= 0:
                self.m = m
                return
            cap = 2 * self.keys.shape[0]
            if self.m + len(keys) > self.max_cells:
                raise MapError(f"map level at {self.resolution} m exceeds max_cells={self.max_cells} voxels "
                               "(memory bound): use a coarser resolution or raise max_cells")
            self.keys, self.ijk, self.cnt, self.s, self.ss = grow_stats(
                self.keys[:self.m], self.ijk[:self.m], self.cnt[:self.m], self.s[:self.m], self.ss[:self.m], cap)
            self.table = rehash(self.keys, self.m, 4 * cap)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.keys, self.ijk, self.cnt, self.s, self.ss, self.table))

    def finish(self, cfg: NdtMapConfig) -> NdtLevel:
        m = self.m
        sel, means, covs = finalise_stats(self.ijk[:m], self.cnt[:m], self.s[:m], self.ss[:m], self.resolution,
                                          cfg.min_points, cfg.eig_ratio, cfg.eig_floor)
        return NdtLevel(self.resolution, self.ijk[sel].astype(np.int32), means, covs,
                        self.cnt[sel].astype(np.int32))


class NdtMapBuilder:
    """Builds an NdtMap incrementally: `add_scan` per scan (placed at its ground-truth pose),
    `add_explored` for the explored positions, `finish` for the map. Memory grows with the number of
    occupied voxels (bounded by cfg.max_cells), never with the number of points or scans."""

    def __init__(self, cfg: NdtMapConfig) -> None:
        self.cfg = cfg
        self.levels = [_LevelAccumulator(r, cfg.max_cells) for r in cfg.resolutions]
        self._explored: list[F64] = []
        self.scans_used = 0
        self.points_seen = 0
        self._last_used: F64 | None = None

    def wants(self, T_map_base: F64) -> bool:
        """Whether a scan at this pose adds to the map under cfg.min_travel_m (call it in time order)."""
        if self._last_used is None:
            return True
        return bool(np.linalg.norm(T_map_base[:3, 3] - self._last_used) >= self.cfg.min_travel_m)

    def new_session(self) -> None:
        """Travel is counted within a session: the next scan is always used."""
        self._last_used = None

    def add_scan(self, points_base: NDArray[np.floating], T_map_base: F64) -> None:
        """Accumulate one scan (N, 3) in base_link at T_map_base (4, 4)."""
        pts = np.ascontiguousarray(points_base)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"add_scan: expected (N, 3) points, found {pts.shape}")
        T = np.asarray(T_map_base, np.float64)
        for lv in self.levels:
            lv.add(pts, T, self.cfg.min_range, self.cfg.max_range)
        self.scans_used += 1
        self.points_seen += len(pts)
        self._last_used = T[:3, 3].copy()

    def add_explored(self, positions: F64) -> None:
        """(K, 3) ground-truth positions (m, `map`) of training scans, used or not."""
        self._explored.append(np.asarray(positions, np.float64).reshape(-1, 3))

    @property
    def nbytes(self) -> int:
        return sum(lv.nbytes for lv in self.levels)

    def finish(self, world_id: str, build_config: dict[str, Any] | None = None, created_utc: str = "") -> NdtMap:
        """The map (build_config default: {"map": cfg}). created_utc "" lets NdtMap.save stamp the file."""
        if self.scans_used == 0:
            raise MapError("no scan was added: the map would be empty")
        levels = tuple(lv.finish(self.cfg) for lv in self.levels)
        if len(levels[0]) == 0:
            raise MapError(f"no voxel reached min_points={self.cfg.min_points}: the map would be empty")
        explored = np.concatenate(self._explored) if self._explored else np.zeros((0, 3))
        cfg = build_config if build_config is not None else {"map": self.cfg.model_dump(mode="json")}
        return NdtMap(levels, explored, world_id, cfg, created_utc)
