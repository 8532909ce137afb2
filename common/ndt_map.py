"""The NDT map artifact: cells of mean and covariance from training scans at ground-truth poses, the
explored training positions (for the uniform baseline), a dense grid index for O(1) cell lookups, the
versioned file it is saved in, and NdtMapConfig, the build config the file carries. It is read by mcl,
the evaluation, the demo and the exports, hence common/; it is built by services/map.

File format (`.npz`, no pickles; FORMAT = "hyloc-ndt-map", VERSION = 1):
- `header`: a uint8 array holding UTF-8 JSON: format, version, world_id, build_config (NdtMapConfig),
  levels [{resolution, n_cells}], n_explored, created_utc, and `sha256` {array name: hex digest of
  dtype|shape|bytes} of every other array;
- per level i: `L{i}_ijk` (M, 3) int32 voxel indices, `L{i}_means` (M, 3) f8 m, `L{i}_covs` (M, 6) f8 m²
  (upper triangle xx, xy, xz, yy, yz, zz, regularised), `L{i}_counts` (M,) int32 points per cell;
- `explored_positions` (K, 3) f8: ground-truth positions of every training scan, in `map`.
`NdtMap.load` refuses, with a MapError naming the file and what it expected and found: a missing or
unreadable file, a non-npz file, a missing header or array, another format or version, a checksum
mismatch (corruption), inconsistent shapes, and (when asked) another world_id. `NdtMap.map_config`
refuses a build config that is not a complete, valid NdtMapConfig.
"""

from __future__ import annotations

import datetime
import hashlib
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, ValidationError, model_validator

from common.config import ServiceConfig, validation_fields
from common.errors import MapError

FORMAT = "hyloc-ndt-map"
VERSION = 1
#: The grid index is dense over the map's bounding box; refuse to build one larger than this.
MAX_GRID_BYTES = 2 << 30

F64 = NDArray[np.float64]


class NdtMapConfig(ServiceConfig):
    """How `hyloc map build` turns training scans at ground-truth poses into an NDT map."""

    resolutions: list[float] = Field(
        default=[1.0], min_length=1, max_length=4,
        description="cell sizes (m) of the map levels; the first is the one the filter scores against")
    min_points: int = Field(default=5, ge=3, description="points a voxel needs to become a cell")
    eig_ratio: float = Field(default=0.01, gt=0, le=1,
                             description="eigenvalues of a cell covariance are raised to >= eig_ratio·λmax")
    eig_floor: float = Field(default=1e-4, gt=0, description="absolute eigenvalue floor (m²)")
    min_range: float = Field(default=1.5, ge=0, description="drop points closer to base_link (m): the robot")
    max_range: float = Field(default=80.0, gt=0, description="drop points farther than this (m)")
    scan_stride: int = Field(default=1, ge=1, description="use every k-th scan of a session")
    min_travel_m: float = Field(
        default=0.5, ge=0,
        description="skip a scan until the robot moved this far since the last used one (no standstill bias)")
    max_cells: int = Field(default=30_000_000, ge=1000,
                           description="per level; the build stops with MapError beyond it (memory bound)")

    @model_validator(mode="after")
    def _check(self) -> NdtMapConfig:
        if any(r <= 0 for r in self.resolutions):
            raise ValueError(f"resolutions must be > 0, found {self.resolutions}")
        if self.max_range <= self.min_range:
            raise ValueError(f"max_range ({self.max_range}) must exceed min_range ({self.min_range})")
        return self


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

    @property
    def map_config(self) -> NdtMapConfig:
        """build_config["map"] as the NdtMapConfig the map was built with. MapError naming the file and the
        field when it is absent, incomplete (a default would silently stand in for what the build used) or
        invalid."""
        where = str(self.source) if self.source is not None else "NDT map (not from a file)"
        raw = self.build_config.get("map")
        if not isinstance(raw, dict):
            raise MapError(f"{where}: build_config['map']: expected the NdtMapConfig the map was built with, "
                           f"found {type(raw).__name__ if raw is not None else 'nothing'}")
        missing = [k for k in NdtMapConfig.model_fields if k not in raw]
        if missing:
            raise MapError(f"{where}: build_config['map'] lacks field(s) {', '.join(missing)} of NdtMapConfig")
        try:
            return NdtMapConfig.model_validate(raw)
        except ValidationError as e:
            raise MapError(f"{where}: build_config['map'] is not a valid NdtMapConfig: {validation_fields(e)}") from e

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

    def content_sha256(self) -> str:
        """One SHA-256 of what the map holds (world, NdtMapConfig, every array), not of when or from where
        it was made: two builds of the same data are equal by it though their files' bytes differ (the
        header's created_utc and the data folder it was built from)."""
        h = hashlib.sha256(json.dumps([self.world_id, self.build_config.get("map")], sort_keys=True).encode())
        for name, a in sorted(self._arrays().items()):
            h.update(f"{name}:{_digest(a)}".encode())
        return h.hexdigest()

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
        except Exception as e:  # zipfile and numpy raise many types on damaged bytes (see _read)
            raise MapError(f"{p}: not an NDT map file (expected a {FORMAT} .npz archive): "
                           f"{type(e).__name__}: {e}") from e
        if "header" not in names:
            raise MapError(f"{p}: not an NDT map file: no 'header' array (found {sorted(names)[:6]})")
        try:
            header = json.loads(bytes(_read(npz, "header", p)).decode())
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError, TypeError) as e:
            raise MapError(f"{p}: corrupt NDT map header (not JSON): {type(e).__name__}: {e}") from e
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
                m = int(meta.get("n_cells", -1))
            except (KeyError, TypeError, ValueError, AttributeError) as e:
                raise MapError(f"{p}: level {i} incomplete or malformed: {type(e).__name__}: {e}") from e
            if not (np.isfinite(res) and res > 0):
                raise MapError(f"{p}: level {i}: expected a resolution > 0 m, found {res}")
            if (ijk.shape != (m, 3) or means.shape != (m, 3) or covs.shape != (m, 6) or counts.shape != (m,)
                    or ijk.dtype != np.int32 or means.dtype != np.float64 or covs.dtype != np.float64
                    or counts.dtype != np.int32):
                raise MapError(f"{p}: level {i}: expected {m} cells as ijk (M,3) int32, means (M,3) f8, "
                               f"covs (M,6) f8, counts (M,); found {ijk.shape} {ijk.dtype}, {means.shape} "
                               f"{means.dtype}, {covs.shape} {covs.dtype}, {counts.shape}")
            levels.append(NdtLevel(res, ijk, means, covs, counts))
        if not levels:
            raise MapError(f"{p}: the map has no levels")
        explored = arrays.get("explored_positions")
        if explored is None or explored.ndim != 2 or explored.shape[1] != 3 or explored.dtype != np.float64:
            raise MapError(f"{p}: expected explored_positions (K, 3) f8, found "
                           f"{None if explored is None else (explored.shape, explored.dtype.str)}")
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
    except Exception as e:  # damaged bytes: BadZipFile, zlib.error, NotImplementedError (a flipped compression
        # method), tokenize.TokenError / SyntaxError (a flipped .npy header), ValueError (pickled data), EOFError
        raise MapError(f"{p}: array {name!r} cannot be read (corrupt file): {e}") from e
