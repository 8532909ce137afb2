"""The NDT map: cells of mean and covariance from training scans at ground-truth poses, the explored
training positions (for the uniform baseline), a dense grid index for O(1) cell lookups, and the
versioned file it is saved in.

File format (`.npz`, no pickles; FORMAT = "hyloc-ndt-map", VERSION = 1):
- `header`: a uint8 array holding UTF-8 JSON: format, version, world_id, build_config (NdtMapConfig),
  levels [{resolution, n_cells}], n_explored, created_utc, and `sha256` {array name: hex digest of
  dtype|shape|bytes} of every other array;
- per level i: `L{i}_ijk` (M, 3) int32 voxel indices, `L{i}_means` (M, 3) f8 m, `L{i}_covs` (M, 6) f8 m²
  (upper triangle xx, xy, xz, yy, yz, zz, regularised), `L{i}_counts` (M,) int32 points per cell;
- `explored_positions` (K, 3) f8: ground-truth positions of every training scan, in `map`.
`NdtMap.load` refuses, with a MapError naming the file and what it expected and found: a missing or
unreadable file, a non-npz file, a missing header or array, another format or version, a checksum
mismatch (corruption), inconsistent shapes, and (when asked) another world_id.
"""

from __future__ import annotations

import datetime
import hashlib
import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np
from numpy.typing import NDArray

from common.errors import MapError
from services.mcl.cells import (
    _grow,
    _rehash,
    _table_shift,
    finalise_stats,
    hash_slot,
    voxel_stats,
)
from services.mcl.config import NdtMapConfig

FORMAT = "hyloc-ndt-map"
VERSION = 1
#: The grid index is dense over the map's bounding box; refuse to build one larger than this.
MAX_GRID_BYTES = 2 << 30

F64 = NDArray[np.float64]


@dataclass(eq=False)
class GridIndex:
    """Dense voxel -> cell index over a level's bounding box: grid (nx, ny, nz) int32 (-1 = no cell)
    holds the cell of voxel offset + (gx, gy, gz)."""

    offset: NDArray[np.int64]
    grid: NDArray[np.int32]

    def lookup(self, ijk: NDArray[np.int64]) -> NDArray[np.int64]:
        """(..., 3) voxel indices -> (...) cell indices, -1 outside the map or where no cell is."""
        g = np.asarray(ijk, np.int64) - self.offset
        shape = np.asarray(self.grid.shape)
        inside = np.all((g >= 0) & (g < shape), axis=-1)
        out = np.full(g.shape[:-1], -1, np.int64)
        gi = g[inside]
        out[inside] = self.grid[gi[:, 0], gi[:, 1], gi[:, 2]]
        return out


@dataclass(eq=False)
class NdtLevel:
    """One resolution of the map: M cells, see the module docstring for the arrays."""

    resolution: float
    ijk: NDArray[np.int32]
    means: F64
    covs: F64
    counts: NDArray[np.int32]
    _index: GridIndex | None = field(default=None, repr=False)
    #: derived views built once per level (e.g. the score kernel's layout), so filters are cheap to create
    cache: dict[str, Any] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def index(self) -> GridIndex:
        """The dense grid index (built on first use). MapError when it would exceed MAX_GRID_BYTES."""
        if self._index is None:
            if len(self) == 0:
                raise MapError(f"map level at {self.resolution} m has no cells: nothing to localise against")
            lo = self.ijk.min(axis=0).astype(np.int64)
            hi = self.ijk.max(axis=0).astype(np.int64)
            shape = tuple(int(v) for v in hi - lo + 1)
            nbytes = 4 * int(np.prod(shape))
            if nbytes > MAX_GRID_BYTES:
                raise MapError(f"map level at {self.resolution} m spans {shape} voxels: its grid index would "
                               f"take {nbytes / 2**30:.1f} GiB (limit {MAX_GRID_BYTES / 2**30:.0f} GiB); "
                               "build the map at a coarser resolution")
            grid = np.full(shape, -1, np.int32)
            g = self.ijk.astype(np.int64) - lo
            grid[g[:, 0], g[:, 1], g[:, 2]] = np.arange(len(self), dtype=np.int32)
            self._index = GridIndex(lo, grid)
        return self._index

    def bounds(self) -> tuple[F64, F64]:
        """Axis-aligned bounding box (min corner, max corner) in metres."""
        return self.ijk.min(0) * self.resolution, (self.ijk.max(0) + 1) * self.resolution


@dataclass(eq=False)
class NdtMap:
    """An NDT map: levels (finest first), explored training positions (K, 3) m in `map`, world_id and the
    NdtMapConfig it was built with (as a dict)."""

    levels: tuple[NdtLevel, ...]
    explored_positions: F64
    world_id: str
    build_config: dict[str, Any]
    created_utc: str = ""
    source: Path | None = None

    @property
    def fine(self) -> NdtLevel:
        return self.levels[0]

    # ------------------------------------------------------------------ file

    def _arrays(self) -> dict[str, np.ndarray]:
        arrays: dict[str, np.ndarray] = {}
        for i, lv in enumerate(self.levels):
            arrays[f"L{i}_ijk"] = np.ascontiguousarray(lv.ijk, np.int32)
            arrays[f"L{i}_means"] = np.ascontiguousarray(lv.means, np.float64)
            arrays[f"L{i}_covs"] = np.ascontiguousarray(lv.covs, np.float64)
            arrays[f"L{i}_counts"] = np.ascontiguousarray(lv.counts, np.int32)
        arrays["explored_positions"] = np.ascontiguousarray(self.explored_positions, np.float64)
        return arrays

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the map atomically (temporary file, then rename). Returns the path."""
        p = Path(path)
        arrays = self._arrays()
        header = {
            "format": FORMAT,
            "version": VERSION,
            "world_id": self.world_id,
            "build_config": self.build_config,
            "levels": [{"resolution": lv.resolution, "n_cells": len(lv)} for lv in self.levels],
            "n_explored": int(self.explored_positions.shape[0]),
            "created_utc": self.created_utc or datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "sha256": {k: _digest(v) for k, v in arrays.items()},
        }
        tmp = p.with_name(p.name + ".tmp")
        p.parent.mkdir(parents=True, exist_ok=True)
        try:
            with open(tmp, "wb") as f:
                np.savez(f, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)  # type: ignore[arg-type]
            os.replace(tmp, p)
        except OSError as e:
            raise MapError(f"{p}: cannot write the map ({e.strerror or e})") from e
        finally:
            if tmp.exists():
                tmp.unlink()
        return p

    @classmethod
    def load(cls, path: str | os.PathLike[str], expected_world_id: str | None = None) -> NdtMap:
        """Read and verify a map file (see the module docstring for what is refused)."""
        p = Path(path)
        try:
            raw = p.read_bytes()
        except FileNotFoundError as e:
            raise MapError(f"{p}: NDT map file not found") from e
        except OSError as e:
            raise MapError(f"{p}: cannot read NDT map ({e.strerror or e})") from e
        try:
            npz = np.load(io.BytesIO(raw), allow_pickle=False)
            names = set(npz.files)
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
            raise MapError(f"{p}: not an NDT map file (expected a {FORMAT} .npz archive): {e}") from e
        if "header" not in names:
            raise MapError(f"{p}: not an NDT map file: no 'header' array (found {sorted(names)[:6]})")
        try:
            header = json.loads(bytes(_read(npz, "header", p)).decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise MapError(f"{p}: corrupt NDT map header (not JSON): {e}") from e
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            found = header.get("format") if isinstance(header, dict) else type(header).__name__
            raise MapError(f"{p}: expected format {FORMAT!r}, found {found!r}")
        if header.get("version") != VERSION:
            raise MapError(f"{p}: expected {FORMAT} version {VERSION}, found version {header.get('version')!r}")
        try:
            sums: dict[str, str] = dict(header["sha256"])
            level_meta = list(header["levels"])
            wid = str(header["world_id"])
            build_config = dict(header["build_config"])
        except (KeyError, TypeError, ValueError) as e:
            raise MapError(f"{p}: corrupt NDT map header: missing or malformed {e}") from e
        arrays: dict[str, np.ndarray] = {}
        for name, expected in sums.items():
            if name not in names:
                raise MapError(f"{p}: array {name!r} listed in the header is missing from the file")
            a = _read(npz, name, p)
            found = _digest(a)
            if found != expected:
                raise MapError(f"{p}: array {name!r} is corrupt: SHA-256 expected {expected[:16]}..., "
                               f"found {found[:16]}...")
            arrays[name] = a
        levels = []
        for i, meta in enumerate(level_meta):
            try:
                ijk, means = arrays[f"L{i}_ijk"], arrays[f"L{i}_means"]
                covs, counts = arrays[f"L{i}_covs"], arrays[f"L{i}_counts"]
                res = float(meta["resolution"])
            except (KeyError, TypeError, ValueError) as e:
                raise MapError(f"{p}: level {i} incomplete: missing {e}") from e
            m = int(meta.get("n_cells", -1))
            if (ijk.shape != (m, 3) or means.shape != (m, 3) or covs.shape != (m, 6) or counts.shape != (m,)
                    or ijk.dtype != np.int32 or means.dtype != np.float64 or covs.dtype != np.float64):
                raise MapError(f"{p}: level {i}: expected {m} cells as ijk (M,3) int32, means (M,3) f8, "
                               f"covs (M,6) f8, counts (M,); found {ijk.shape} {ijk.dtype}, {means.shape} "
                               f"{means.dtype}, {covs.shape} {covs.dtype}, {counts.shape}")
            levels.append(NdtLevel(res, ijk, means, covs, counts))
        if not levels:
            raise MapError(f"{p}: the map has no levels")
        explored = arrays.get("explored_positions")
        if explored is None or explored.ndim != 2 or explored.shape[1] != 3:
            raise MapError(f"{p}: expected explored_positions (K, 3), found "
                           f"{None if explored is None else explored.shape}")
        if expected_world_id is not None and wid != expected_world_id:
            raise MapError(f"{p}: map of world {wid!r}, expected world {expected_world_id!r} "
                           "(built from another dataset or split)")
        return cls(tuple(levels), explored, wid, build_config, str(header.get("created_utc", "")), p)


def _digest(a: np.ndarray) -> str:
    h = hashlib.sha256(f"{a.dtype.str}|{a.shape}|".encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _read(npz: Any, name: str, p: Path) -> np.ndarray:
    try:
        return np.asarray(npz[name])
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise MapError(f"{p}: array {name!r} cannot be read (corrupt file): {e}") from e


# ---------------------------------------------------------------------- incremental build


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
            m = _merge(self.table, _table_shift(self.table.shape[0]), self.keys, self.ijk, self.cnt, self.s,
                       self.ss, self.m, keys, ijk, cnt, s, ss)
            if m >= 0:
                self.m = m
                return
            cap = 2 * self.keys.shape[0]
            if self.m + len(keys) > self.max_cells:
                raise MapError(f"map level at {self.resolution} m exceeds max_cells={self.max_cells} voxels "
                               "(memory bound): use a coarser resolution or raise max_cells")
            self.keys, self.ijk, self.cnt, self.s, self.ss = _grow(
                self.keys[:self.m], self.ijk[:self.m], self.cnt[:self.m], self.s[:self.m], self.ss[:self.m], cap)
            self.table = _rehash(self.keys, self.m, 4 * cap)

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

    def finish(self, world_id: str, build_config: dict[str, Any] | None = None) -> NdtMap:
        if self.scans_used == 0:
            raise MapError("no scan was added: the map would be empty")
        levels = tuple(lv.finish(self.cfg) for lv in self.levels)
        if len(levels[0]) == 0:
            raise MapError(f"no voxel reached min_points={self.cfg.min_points}: the map would be empty")
        explored = np.concatenate(self._explored) if self._explored else np.zeros((0, 3))
        cfg = build_config if build_config is not None else {"map": self.cfg.model_dump(mode="json")}
        return NdtMap(levels, explored, world_id, cfg,
                      datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"))
