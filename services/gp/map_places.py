"""Map places: places System 1 can propose that no training session drove, rendered from the NDT map.

A place bank holds training frames. A robot on a street the training never drove (11.7 % of the campus attempts,
bench/RESULTS.md) has no bank frame within tens of metres of it, and every candidate System 1 verifies there is a
look-alike hundreds of metres off. The NDT map, though, saw those streets from the streets beside them: System 2
succeeds on all 13 failed campus attempts of the tenth session when seeded 3 m from the truth. So the map itself
proposes places: positions on its open ground, `spacing_m` apart and at least `min_bank_m` from every bank frame
(where the bank has the place its own frames match four times closer), each with the polar descriptor
(services/gp/polar.py) of a BEV rendered from the map's cells around it — their means and their tops (mean z +
√3 σ_z, the top of a cell the points fill evenly) — through the live renderer (services/bev/render.py), axes along
the map's.

A render sees what one drive does not (the far side of a building), so it matches a live descriptor less closely
than a bank frame of the same place; it still matches the right place better than any other: on the failed campus
frames, the render at the truth beats every render elsewhere in 85 % of them and the best bank frame in 77 %.
Rotation-invariant keys do not find it (the mean level per ring finds a place within 3 m among the 50 nearest in
5 % of those frames; its column-normalised or occupancy variants, ring spectra and column histograms 5–31 % among
500), because what a render adds changes every ring. The full match does, so `search` matches every place, cheaply:
at half resolution in rings and sectors (each bin the max of 2 × 2), which keeps the right place first for 72 %
of those frames, then the `k` best again at full resolution for the heading and the distance that competes with
the bank's candidates (74 % within 3 m; the campus's 13 418 places of then added 2.7 ms to a verified seed on one
core; its 22 039 reachable ones are searched only where the bank's best match is poor,
MultimodalConfig.map_places_above).

Where (`open_ground`, `place_positions`): on the map's open ground a robot could reach. Observed ground
(`ground_positions`) is a map column (the cells of one x, y) whose lowest cell is flat (σ_z < FLAT_STD_M), at that
cell's mean z. But the map was built from the training streets, and a street none of them drove is often only its
walls in it: on the campus, 73 of 2 969 test frames (every 5th) had no observed-ground place within 3 m although
the map has cells within 20 m, and System 1 missed every one. So every fine-level column counts, observed or
not, at its own ground where observed and else at the median of the observed ground within GROUND_FROM_M (a street
beside the explored ones is about as high as the ground seen around it); it is open where no cell lies between
CLEAR_LOW_M and CLEAR_HIGH_M over that ground within CLEAR_RADIUS_M (room for the robot) and a cell lies within
NEAR_CELLS_M (something to render); and a robot could reach it when it is connected through open columns to one a
training session drove through (a room whose walls the map saw all round is not). One place per `spacing_m` block,
the column nearest the block's centre. The base frame sits `base_height` above the ground: the median height of
the map's explored (training) positions over the observed ground under them.

How (`MapRenderer`): the map's cells and, where the map holds no point, flat ground out to `ground_fill_m`. A lidar
sees the ground all round it, densely out to where its lower beams meet it (the HDL-32E's −4° and −2.67° beams at
19 and 28 m on flat ground); the map, built from other streets, rarely holds the ground of the street itself, and
a render without it differs from the live BEV most in the rings nearest the robot. On the campus (every 5th test
frame) recall@1 within 5 m was 89.3 % with the observed-ground places and no fill, 89.7 % with the reachable ones,
90.5 / 90.8 / 90.9 / 91.3 % with 15 / 20 / 25 / 30 m of fill; on the tiny world of the tests, places alone found
the place within 3 m for 90 / 98 / 96 / 88 % of the frames away from the bank with 0 / 20 / 25 / 30 m. 25 m, the
default, is good on both (bench/RESULTS.md, fifteenth session).

Stored in the model file (state.map_places, covered by its SHA-256; `hyloc gp places`), next to the place bank.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import Field
from scipy import ndimage
from scipy.spatial import cKDTree

from common.config import ServiceConfig
from common.errors import ModelError
from common.ndt_map import NdtMap
from services.bev.config import BevConfig
from services.bev.render import render_bev
from services.gp.polar import ColumnSpectra, PolarGrid, best_matches

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

#: a column's lowest cell is ground when its vertical std is under this (m)
FLAT_STD_M = 0.15
#: a place needs no cell mean between these heights above its ground (m) ...
CLEAR_LOW_M, CLEAR_HIGH_M = 0.5, 2.5
#: ... within this horizontal radius (m)
CLEAR_RADIUS_M = 1.5
#: ground the map never saw takes the median level of the observed ground within GROUND_FROM_M (its GROUND_K
#: nearest columns): a street beside the explored ones is about as high as the ground seen around it
GROUND_K, GROUND_FROM_M = 8, 15.0
#: a place needs a map cell within this (m): a render of nothing matches nothing
NEAR_CELLS_M = 10.0


class GpPlacesConfig(ServiceConfig):
    """`hyloc gp places`: which model gets map places, from which NDT map, how dense."""

    model: str = Field(default="", description="trained model with a place bank holding polar descriptors "
                       "(rewritten in place unless out)")
    map: str = Field(default="", description="the NDT map of the model's world (hyloc map build)")
    out: str = Field(default="", description="write the model with its places here instead (empty: in place)")
    spacing_m: float = Field(default=3.0, gt=0, description="one place per this many metres of open ground, "
                             "each way (System 2 converges from seeds 3 m off)")
    min_bank_m: float = Field(default=4.0, ge=0, description="no place nearer than this to a bank frame (the "
                              "bank's own frames match four times closer where it has the place)")
    ground_fill_m: float = Field(default=25.0, ge=0, description="render flat ground under the robot out to "
                                 "this range where the map holds no point (a lidar sees the ground around it; the "
                                 "map, built from other streets, rarely has it): 0 renders the map's cells alone")
    progress: bool = Field(default=True, description="show progress")


def pool_descriptors(polar: U8) -> U8:
    """(..., rings, sectors) -> (..., rings // 2, sectors // 2): each bin the highest of its 2 × 2 (an odd last
    ring or sector is dropped): the coarse pass of `MapPlaces.search`."""
    r, s = polar.shape[-2] // 2 * 2, polar.shape[-1] // 2 * 2
    d = np.asarray(polar, np.uint8)[..., :r, :s]
    return d.reshape(*d.shape[:-2], r // 2, 2, s // 2, 2).max(axis=(-3, -1))


@dataclass(frozen=True, eq=False)
class PooledSpectra:
    """Place descriptors pooled 2 × 2 (pool_descriptors), their column spectra laid out for one query against
    all of them: the column sums are a (1, rings) @ (rings, V) product per frequency, over contiguous rows of V.
    The pass reads every place's spectra once, so its bytes are its cost; in this layout, with no select and the
    division in place, it adds 1.75× less to a seed than with the places in the middle axis (bench/RESULTS.md,
    thirteenth session)."""

    columns: NDArray[np.complex64]  # (freqs, pooled rings, V)
    valid: NDArray[np.complex64]  # (freqs, V)
    sectors: int  # pooled

    @staticmethod
    def of(polar: U8) -> PooledSpectra:
        spectra = ColumnSpectra.of(pool_descriptors(polar), np.complex64)
        return PooledSpectra(np.ascontiguousarray(spectra.columns.transpose(2, 1, 0)),
                             np.ascontiguousarray(spectra.valid.T), spectra.sectors)

    def distances(self, polar: U8) -> F64:
        """A query descriptor (rings, sectors), pooled alike, against every place: the best distance over all
        shifts (V,), as services.gp.polar.best_matches of the pooled descriptors gives it. Where a pair has no
        column non-empty in both, its cosine sum is 0 too, so 1 − max(cos_sum / max(count, 1)) is best_matches'
        1 without a select; in place, as each pass over (sectors, V) floats costs as much as the product."""
        q = ColumnSpectra.of(pool_descriptors(polar), np.complex64)
        cos_sum = np.fft.irfft((np.conj(q.columns[0]).T[:, None, :] @ self.columns)[:, 0], n=self.sectors, axis=0)
        count = np.fft.irfft(np.conj(q.valid[0])[:, None] * self.valid, n=self.sectors, axis=0)
        np.maximum(np.rint(count, out=count), 1.0, out=count)
        return np.asarray(1.0 - np.divide(cos_sum, count, out=cos_sum).max(axis=0), np.float64)


@dataclass(frozen=True, eq=False)
class MapPlaces:
    """Places rendered from the map: positions (V, 3) of base_link in `map` (heading free: a match finds it) and
    polar descriptors (V, rings, sectors) u8 of their renders (heading 0 along the map's +x)."""

    positions: F64
    polar: U8
    _coarse: PooledSpectra = field(init=False, repr=False)  # half resolution: each bin the max of 2 × 2

    def __post_init__(self) -> None:
        v = len(self.positions)
        if (self.positions.shape != (v, 3) or v == 0 or self.polar.ndim != 3 or len(self.polar) != v
                or self.polar.dtype != np.uint8 or self.polar.shape[1] < 2 or self.polar.shape[2] < 4):
            raise ValueError(f"MapPlaces: expected positions (V, 3) with V > 0 and polar descriptors (V, rings >= 2, "
                             f"sectors >= 4) u8, found {self.positions.shape} and {self.polar.shape} "
                             f"{self.polar.dtype}")
        object.__setattr__(self, "_coarse", PooledSpectra.of(self.polar))

    def __len__(self) -> int:
        return len(self.positions)

    def coarse_distances(self, polar: U8) -> F64:
        """A query descriptor (rings, sectors) against every place at half resolution: the best distance over all
        shifts (V,), as services.gp.polar.best_matches of the pooled descriptors gives it."""
        if np.shape(polar) != self.polar.shape[1:]:
            raise ValueError(f"MapPlaces.coarse_distances: expected a descriptor of the places' "
                             f"{self.polar.shape[1]} rings × {self.polar.shape[2]} sectors, found {np.shape(polar)}")
        return self._coarse.distances(polar)

    def search(self, polar: U8, k: int) -> tuple[NDArray[np.int64], F64, F64]:
        """The k places matching a query descriptor (rings, sectors) best at half resolution, matched again at
        full resolution: their indices (k,), distances (k,) and the query's yaw in `map` (k,) rad, best first."""
        d = self.coarse_distances(polar)
        k = min(k, len(d))
        idx = np.argpartition(d, k - 1)[:k]
        match, yaw = best_matches(polar, ColumnSpectra.of(self.polar[idx], np.complex64))
        order = np.argsort(match, kind="stable")
        return idx[order].astype(np.int64), match[order], yaw[order]

    def state(self) -> dict[str, torch.Tensor]:
        """The tensors stored in a checkpoint's state.map_places."""
        return {"positions": torch.from_numpy(np.ascontiguousarray(self.positions, np.float64)),
                "polar": torch.from_numpy(np.ascontiguousarray(self.polar, np.uint8))}

    @staticmethod
    def from_state(state: object, name: str, polar_shape: tuple[int, int] | None) -> MapPlaces:
        """The places of a checkpoint's state.map_places, whose descriptors must be of the bank's (rings,
        sectors) `polar_shape`; ModelError naming the file when malformed."""
        if not (isinstance(state, dict) and isinstance(state.get("positions"), torch.Tensor)
                and isinstance(state.get("polar"), torch.Tensor) and state["polar"].dtype == torch.uint8):
            raise ModelError(f"{name}: state.map_places: expected tensors positions and polar (uint8)")
        try:
            places = MapPlaces(state["positions"].double().numpy(), state["polar"].numpy())
        except ValueError as e:
            raise ModelError(f"{name}: state.map_places: {e}") from e
        if polar_shape is None:
            raise ModelError(f"{name}: state.map_places: map places, but the place bank holds no polar descriptors "
                             f"to match them with (rebuild both: hyloc gp bank, then hyloc gp places)")
        if places.polar.shape[1:] != polar_shape:
            raise ModelError(f"{name}: state.map_places: descriptors of {places.polar.shape[1:]} (rings, sectors), "
                             f"but the place bank's are {polar_shape} (rebuild them: hyloc gp places)")
        if not np.all(np.isfinite(places.positions)):
            raise ModelError(f"{name}: state.map_places: expected finite positions")
        return places


def open_ground(ndt_map: NdtMap) -> F64:
    """The map's open ground a robot could reach (module docstring): one position per fine-level column, x, y
    and the ground's z in `map` (P, 3), observed or not. Empty where the map has no ground or no explored
    position on open ground."""
    lev = ndt_map.fine
    res = float(lev.resolution)
    observed = ground_positions(ndt_map, res)
    if len(observed) == 0:
        return np.zeros((0, 3))
    xy = lev.means[:, :2]
    lo = np.floor(xy.min(axis=0) / res).astype(np.int64) - 1
    shape = tuple(int(n) for n in np.floor(xy.max(axis=0) / res).astype(np.int64) - lo + 2)
    col = np.floor(xy / res).astype(np.int64) - lo
    centres = (np.stack(np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij"), -1) + lo + 0.5) * res
    seen = np.zeros(shape, bool)
    seen[col[:, 0], col[:, 1]] = True
    near_cells = ndimage.binary_dilation(seen, _disk(NEAR_CELLS_M, res))  # (the only columns that can be places)
    # the ground under each column: its own where observed, else the median of the observed ground near it
    d, j = cKDTree(observed[:, :2]).query(centres[near_cells], k=GROUND_K, distance_upper_bound=GROUND_FROM_M)
    z_near = np.where(np.isfinite(d), observed[np.minimum(j, len(observed) - 1), 2], np.nan)
    known = np.isfinite(d[:, 0])
    z_known = np.full(len(z_near), np.nan)
    z_known[known] = np.nanmedian(z_near[known], axis=1)
    z = np.full(shape, np.nan)
    z[near_cells] = z_known
    own = np.floor(observed[:, :2] / res).astype(np.int64) - lo
    z[own[:, 0], own[:, 1]] = observed[:, 2]
    # room for the robot: no cell in its height band over that ground within CLEAR_RADIUS_M
    z_col = z[col[:, 0], col[:, 1]]
    in_band = (lev.means[:, 2] > z_col + CLEAR_LOW_M) & (lev.means[:, 2] < z_col + CLEAR_HIGH_M)
    blocked = np.zeros(shape, bool)
    blocked[col[in_band, 0], col[in_band, 1]] = True
    blocked = ndimage.binary_dilation(blocked, _disk(CLEAR_RADIUS_M, res))
    # reachable: connected (8-neighbours) to a column a training session drove through
    parts, _ = ndimage.label(~blocked & np.isfinite(z) & near_cells, np.ones((3, 3), bool))
    e = np.floor(ndt_map.explored_positions[:, :2] / res).astype(np.int64) - lo
    e = e[np.all((e >= 0) & (e < np.array(shape)), axis=1)]
    reached = np.unique(parts[e[:, 0], e[:, 1]])
    reach = np.isin(parts, reached[reached > 0])
    return np.concatenate([centres[reach], z[reach][:, None]], axis=1)


def _disk(radius_m: float, res: float) -> NDArray[np.bool_]:
    """A structuring element: the columns within radius_m of the middle one, on a grid of res m."""
    r = int(np.ceil(radius_m / res))
    i, j = np.mgrid[-r:r + 1, -r:r + 1]
    return np.asarray(np.hypot(i, j) * res <= radius_m + 1e-9)


def ground_positions(ndt_map: NdtMap, spacing_m: float) -> F64:
    """The map's observed open ground (module docstring: flat lowest cells with room for the robot), one position
    per spacing_m × spacing_m block (the ground column nearest the block's centre): (P, 3) x, y and the ground's
    z, in `map`."""
    lev = ndt_map.fine
    z, zz = lev.means[:, 2], lev.covs[:, 5]
    low = _least_per_group(lev.ijk[:, :2].astype(np.int64), z)  # the lowest cell of each column
    ground = lev.means[low[np.sqrt(np.maximum(zz[low], 0.0)) < FLAT_STD_M]]
    if len(ground) == 0:
        return np.zeros((0, 3))
    # room for the robot: no cell between CLEAR_LOW_M and CLEAR_HIGH_M over the ground nearby
    near = cKDTree(lev.means[:, :2]).query_ball_point(ground[:, :2], CLEAR_RADIUS_M)
    clear = np.array([not np.any((z[n] > g + CLEAR_LOW_M) & (z[n] < g + CLEAR_HIGH_M))
                      for n, g in zip(near, ground[:, 2], strict=True)], bool)
    ground = ground[clear]
    if len(ground) == 0:
        return np.zeros((0, 3))
    block = np.floor(ground[:, :2] / spacing_m).astype(np.int64)
    d2 = np.sum((ground[:, :2] - (block + 0.5) * spacing_m) ** 2, axis=1)
    return ground[_least_per_group(block, d2)]


def _least_per_group(keys: NDArray[np.int64], by: F64) -> NDArray[np.int64]:
    """For rows keys (N, 2) grouped by equal keys: the index of each group's smallest `by` (N,), groups in
    key order (ties: the first)."""
    order = np.lexsort((by, keys[:, 1], keys[:, 0]))
    first = np.r_[True, np.any(keys[order][1:] != keys[order][:-1], axis=1)]
    return order[first]


def base_height(ndt_map: NdtMap, ground: F64) -> float:
    """The median height (m) of the map's explored (training) positions over the nearest ground position."""
    explored = ndt_map.explored_positions
    if len(explored) == 0 or len(ground) == 0:
        raise ValueError("base_height: the map has no explored positions or no ground to measure against")
    _, j = cKDTree(ground[:, :2]).query(explored[:, :2])
    return float(np.median(explored[:, 2] - ground[j, 2]))


class MapRenderer:
    """BEVs rendered from the map's cells (their means and tops) at base_link positions, axes along the map's,
    standing on flat ground base_height_m below base_link out to ground_fill_m (0: none; module docstring), as
    polar descriptors: the points and their tree are built once for every render of a run."""

    def __init__(self, ndt_map: NdtMap, bev: BevConfig, grid: PolarGrid, ground_fill_m: float = 0.0,
                 base_height_m: float = 0.0) -> None:
        lev = ndt_map.fine
        top = lev.means.copy()
        top[:, 2] += np.sqrt(3.0) * np.sqrt(np.maximum(lev.covs[:, 5], 0.0))
        self.points = np.concatenate([lev.means, top])
        self.tree = cKDTree(self.points[:, :2])
        self.bev, self.grid = bev, grid
        # a descriptor bins pixels whose centres lie within range_m: points beyond that and half a pixel's
        # diagonal cannot reach one, so they are not gathered (half the points of a render at the BEV's corners)
        self.reach = min(0.5 * bev.size_m * np.sqrt(2.0), grid.range_m + bev.resolution_m)
        # flat ground base_height_m under base_link at every pixel centre within ground_fill_m, in base_link:
        # a pixel keeps its highest point, so the map's own points stand on it
        c = (np.arange(bev.pixels) + 0.5) * bev.resolution_m - 0.5 * bev.size_m
        x, y = (a.ravel() for a in np.meshgrid(c, c, indexing="ij"))
        fill = np.hypot(x, y) < ground_fill_m
        self.ground = np.stack([x[fill], y[fill], np.full(int(fill.sum()), -base_height_m)], axis=1)

    def polar(self, positions: F64, progress: Any = None) -> U8:
        """The polar descriptors (V, rings, sectors) u8 of the renders at positions (V, 3) in `map` (`progress`:
        a bar to advance by one per render)."""
        out = np.zeros((len(positions), self.grid.rings, self.grid.sectors), np.uint8)
        for v, p in enumerate(positions):
            near = self.points[self.tree.query_ball_point(p[:2], self.reach)]
            local = np.concatenate([near - p, self.ground]).astype(np.float32)
            out[v] = self.grid.descriptors(render_bev(local, self.bev))
            if progress is not None:
                progress.update(1)
        return out


def place_positions(ndt_map: NdtMap, bank_positions: F64, spacing_m: float, min_bank_m: float
                    ) -> tuple[F64, float]:
    """Map places' base_link positions (V, 3) in `map` (module docstring): on open ground a robot could reach,
    one per spacing_m × spacing_m block (the column nearest its centre), at least min_bank_m from every bank
    position (M, 3); and the base height over the ground (m) they sit at. V may be 0."""
    observed = ground_positions(ndt_map, spacing_m)
    ground = open_ground(ndt_map)
    if len(observed) == 0 or len(ground) == 0:
        return np.zeros((0, 3)), 0.0
    h = base_height(ndt_map, observed)
    block = np.floor(ground[:, :2] / spacing_m).astype(np.int64)
    d2 = np.sum((ground[:, :2] - (block + 0.5) * spacing_m) ** 2, axis=1)
    ground = ground[_least_per_group(block, d2)]
    d, _ = cKDTree(np.asarray(bank_positions, np.float64)[:, :2]).query(ground[:, :2])
    return ground[d >= min_bank_m] + np.array([0.0, 0.0, h]), h


def build_map_places(ndt_map: NdtMap, bank_positions: F64, bev: BevConfig, grid: PolarGrid, spacing_m: float,
                     min_bank_m: float, progress: bool = False, ground_fill_m: float = 0.0
                     ) -> tuple[MapPlaces | None, float]:
    """The map places (module docstring) at least min_bank_m from every bank position (M, 3), rendered on
    `grid` with flat ground out to ground_fill_m, and their base height (m); None where the map has no open
    ground away from the bank."""
    from common.progress import progress_bar

    positions, h = place_positions(ndt_map, bank_positions, spacing_m, min_bank_m)
    if len(positions) == 0:
        return None, h
    bar = progress_bar(total=len(positions), desc="map places", unit="place", disable=not progress)
    try:
        polar = MapRenderer(ndt_map, bev, grid, ground_fill_m, h).polar(positions, bar)
    finally:
        bar.close()
    return MapPlaces(positions, polar), h


def add_map_places(path: str, places: MapPlaces | None, about: dict[str, Any], out: str | None = None) -> str:
    """Rewrite the model file `path` (or write `out`) with `places` in state.map_places (None: removes them) and
    `about` (how they were built) in meta.map_places; the SHA-256 covers both. Returns the new SHA-256."""
    from common.gp_checkpoint import load_checkpoint, save_checkpoint

    meta, state = load_checkpoint(path)
    state.pop("map_places", None)
    meta.pop("map_places", None)
    if places is not None:
        state["map_places"] = places.state()
        meta["map_places"] = {**about, "places": len(places)}
    return save_checkpoint(out if out is not None else path, meta, state)
