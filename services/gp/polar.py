"""Polar max-height descriptors of BEVs, matched over every heading: how System 1 verifies its candidate places.

The place bank's candidates are the training frames nearest a query in feature space. Among them the right place
is there for most frames but is often not the nearest (the features are smooth, and a look-alike street is near
in them). Which candidate is right is a question about geometry, and the BEV already holds it: this module
bins the BEV's pixels in polar coordinates about the robot — `rings` of equal width out to `range_m` by `sectors`
of equal angle, sector 0 at +x (forward), counter-clockwise (REP-103) — and keeps each bin's highest level
(the BEV's u8 height levels, 0 where empty). Two descriptors are compared as Scan Context compares its own
(Kim & Kim, IROS 2018; bench/scancontext.py is the single-scan peer): the mean cosine of their sector columns,
over the columns non-empty in both, at every circular column shift; the best shift is the heading between them.

A BEV of 10 scans in a 100 m window is denser than one scan, and its pixel grid makes the binning a fixed
gather: `PolarGrid` holds, once per BEV geometry, which bin each pixel falls in, so a descriptor is one
`np.maximum.reduceat` over the pixels (about 0.1 ms per 200 × 200 BEV).

Geometry (services/bev/render.py): pixel (row i, col j) of an S × S BEV at `resolution_m` has its centre at
x = (S/2 − i − 1/2) · res forward and y = (S/2 − j − 1/2) · res left of the robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


@dataclass(frozen=True, eq=False)
class PolarGrid:
    """Which polar bin each pixel of an S × S BEV falls in (module docstring), for `descriptors`."""

    pixels: int
    resolution_m: float
    rings: int
    sectors: int
    range_m: float
    _pixels_in_order: NDArray[np.int64] = field(init=False, repr=False)  # flat pixel indices, sorted by bin
    _bin_starts: NDArray[np.int64] = field(init=False, repr=False)  # where each non-empty bin starts in that order
    _bins: NDArray[np.int64] = field(init=False, repr=False)  # the bin of each start

    def __post_init__(self) -> None:
        if self.pixels < 1 or self.resolution_m <= 0 or self.rings < 1 or self.sectors < 2 or self.range_m <= 0:
            raise ValueError(f"PolarGrid: expected pixels >= 1, resolution_m > 0, rings >= 1, sectors >= 2, "
                             f"range_m > 0, found {self.pixels}, {self.resolution_m}, {self.rings}, {self.sectors}, "
                             f"{self.range_m}")
        centre = self.pixels / 2.0 - 0.5
        i, j = np.mgrid[0:self.pixels, 0:self.pixels]
        x, y = (centre - i) * self.resolution_m, (centre - j) * self.resolution_m
        r = np.hypot(x, y)
        ring = np.floor(r * (self.rings / self.range_m)).astype(np.int64)
        # arctan2 in (-π, π] -> [0, 2π); a tiny negative angle can round to exactly 2π, hence the clamp
        sector = np.minimum(np.floor(np.mod(np.arctan2(y, x), 2 * np.pi) * (self.sectors / (2 * np.pi)))
                            .astype(np.int64), self.sectors - 1)
        flat_bin = np.where(r < self.range_m, ring * self.sectors + sector, -1).ravel()
        inside = np.flatnonzero(flat_bin >= 0)
        order = inside[np.argsort(flat_bin[inside], kind="stable")]
        sorted_bins = flat_bin[order]
        starts = np.flatnonzero(np.r_[True, sorted_bins[1:] != sorted_bins[:-1]])
        object.__setattr__(self, "_pixels_in_order", order)
        object.__setattr__(self, "_bin_starts", starts)
        object.__setattr__(self, "_bins", sorted_bins[starts])

    def descriptors(self, images: NDArray[np.uint8]) -> U8:
        """BEVs (..., S, S) u8 -> descriptors (..., rings, sectors) u8: each bin's highest level, 0 if empty."""
        img = np.asarray(images, np.uint8)
        if img.shape[-2:] != (self.pixels, self.pixels):
            raise ValueError(f"PolarGrid.descriptors: expected BEVs of {self.pixels} × {self.pixels} px, found shape "
                             f"{img.shape}")
        lead = img.shape[:-2]
        flat = img.reshape(-1, self.pixels * self.pixels)[:, self._pixels_in_order]
        out = np.zeros((flat.shape[0], self.rings * self.sectors), np.uint8)
        out[:, self._bins] = np.maximum.reduceat(flat, self._bin_starts, axis=1)
        return out.reshape(*lead, self.rings, self.sectors)


@lru_cache(maxsize=8)
def polar_grid(pixels: int, resolution_m: float, rings: int, sectors: int, range_m: float) -> PolarGrid:
    """The PolarGrid of one BEV geometry, built once per process (a server sees one geometry)."""
    return PolarGrid(pixels, resolution_m, rings, sectors, range_m)


def _unit_columns(desc: NDArray[np.floating] | U8) -> tuple[F64, F64]:
    """Columns (sectors) scaled to unit L2 norm over the rings (empty columns stay 0), and the non-empty mask."""
    d = np.asarray(desc, dtype=np.float64)
    norm = np.linalg.norm(d, axis=-2, keepdims=True)
    valid = norm > 0
    return np.divide(d, norm, out=np.zeros_like(d), where=valid), valid[..., 0, :].astype(np.float64)


@dataclass(frozen=True, eq=False)
class ColumnSpectra:
    """Descriptors (K, N_r, N_s) prepared for `shift_distances`: the real FFT along the sectors of their unit
    columns, columns (K, N_r, N_s//2+1), and of their non-empty-column masks, valid (K, N_s//2+1).

    A place bank keeps its frames' spectra (`of(..., np.complex64)`: half the memory of complex128, distances
    within 1e-6 of it), so a query transforms only itself: 0.3 instead of 0.9 ms for 67 candidates."""

    columns: NDArray[np.complexfloating]
    valid: NDArray[np.complexfloating]
    sectors: int

    @staticmethod
    def of(desc: NDArray[np.floating] | U8, dtype: type[np.complexfloating] = np.complex128) -> ColumnSpectra:
        cn, cv = _unit_columns(np.asarray(desc)[None] if np.ndim(desc) == 2 else desc)
        real = np.float32 if dtype == np.complex64 else np.float64  # np.fft keeps float32 in complex64
        return ColumnSpectra(np.fft.rfft(cn.astype(real), axis=-1), np.fft.rfft(cv.astype(real), axis=-1),
                             int(cn.shape[-1]))

    def take(self, idx: NDArray[np.integer]) -> ColumnSpectra:
        """The spectra of descriptors idx (K',)."""
        return ColumnSpectra(self.columns[idx], self.valid[idx], self.sectors)


def shift_distances(query: NDArray[np.floating] | U8, cands: NDArray[np.floating] | U8 | ColumnSpectra) -> F64:
    """Scan Context distance of `query` (N_r, N_s) to each candidate of `cands` (K, N_r, N_s), or their
    ColumnSpectra, at every column shift: (K, N_s) float64, entry [k, n] comparing query column j with candidate
    column (j + n) mod N_s; 0 is identical, 1 unrelated.

    Both the column-cosine sum and the count of columns non-empty in both are circular cross-correlations along
    the sectors, so one real FFT gives them for all K × N_s shifts. A pair with no common non-empty column is 1.
    """
    c = cands if isinstance(cands, ColumnSpectra) else ColumnSpectra.of(cands)
    q = ColumnSpectra.of(query, np.complex64 if c.columns.dtype == np.complex64 else np.complex128)
    n = c.sectors
    if q.sectors != n or q.columns.shape[1:] != c.columns.shape[1:]:
        raise ValueError(f"shift_distances: expected a query of the candidates' {c.columns.shape[1]} rings × {n} "
                         f"sectors, found {np.shape(query)}")
    cos_sum = np.fft.irfft(np.einsum("rf,krf->kf", np.conj(q.columns[0]), c.columns), n=n, axis=-1)
    count = np.rint(np.fft.irfft(np.conj(q.valid) * c.valid, n=n, axis=-1))
    return np.where(count > 0, 1.0 - cos_sum / np.maximum(count, 1.0), 1.0).astype(np.float64)


def shift_yaw(shift: NDArray[np.integer] | int, sectors: int) -> F64:
    """The heading (rad, in (−π, π]) of the query relative to a candidate matched at column shift `shift`:
    yaw_query = yaw_candidate + this (Scan Context's convention, bench/scancontext.py)."""
    s = np.asarray(shift, np.int64) % sectors
    return np.asarray(2 * np.pi * np.where(s <= sectors // 2, s, s - sectors) / sectors, np.float64)


def best_matches(query: NDArray[np.floating] | U8, cands: NDArray[np.floating] | U8 | ColumnSpectra
                 ) -> tuple[F64, F64]:
    """Per candidate (K, N_r, N_s; or their ColumnSpectra): the smallest distance over all shifts (K,) and the
    query's yaw relative to the candidate at that shift (K,) rad."""
    d = shift_distances(query, cands)
    shift = np.argmin(d, axis=1)
    return d[np.arange(len(d)), shift], shift_yaw(shift, d.shape[1])
