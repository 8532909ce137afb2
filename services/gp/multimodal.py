"""The multimodal System 1 (issue 12): "one of these places" instead of one Gaussian.

The SVGP's mean is a smooth regressor: among look-alike places it lands between them (a mean that is
nowhere) or on one of them with false confidence. Its deep-kernel features, though, are trained so that
near features mean near poses (the kernel-alignment term, services/gp/losses.py), so the training frames
nearest a query's feature are candidate places. The seed's components are:

- the place bank: GP features (M, D) of the training frames, one per `stride_m` of travel (or
  `yaw_stride_deg` of turning), with their poses — stored in the model file (`state.place_bank`, covered by
  its SHA-256), built by `hyloc gp train` at the end and by `hyloc gp bank` for an existing model;
- per query: the `neighbours` nearest bank entries by feature distance d, each weighted
  exp(−(d² − d₀²) / 2(τ·ℓ)²) (ℓ the GP kernel's lengthscale: the distance at which the GP itself stops
  trusting a feature; d₀ the nearest), plus the GP's own prediction with the nearest's weight (`gp_weight`);
- `turned_query`: the BEV turned 180° is queried too, and its neighbours compete on feature distance, each
  standing for its bank frame's pose turned half a turn: the network never saw a street from the direction
  it was not driven in, and the turned BEV is what that street looks like from there (on the campus it
  raised the share of frames with a component within 5 m from 68 % to 78 %);
- greedy merging, heaviest first: a candidate within `merge_radius_m` of a component's mean joins it; a
  component's position is its members' weighted mean, its covariance their weighted scatter plus, for the
  component holding the GP's mean, the GP's predictive variance (at least `min_position_std_m`²), for a place
  the bank alone found `bank_std_m`² (the GP's variance is about its own mean, not about a retrieved place);
- its orientation: its heaviest bank frame's true orientation (the quaternion branch's when it has none);
- the `components` heaviest kept, weights normalised.

`verify` (where the bank holds polar descriptors of its frames' BEVs, services/gp/polar.py): the candidates are
the query's feature neighbours and the `ring_key_candidates` bank frames nearest the BEV's ring key (the turned
query's neighbours too with `verified_turned_query`: off, since the ring keys and the heading-free match find the
streets driven the other way without a second forward pass — the same recall@1 on the small world, the campus
and the yard, 1.5 ms less a seed), and each is weighted by how well the BEV's polar descriptor matches its own
at the best heading, exp(−(d − d_min) / `verify_temperature`), instead of by feature distance; the best shift
turns the bank frame's orientation to the query's, so a street driven the other way needs no half-turn rule.
The GP's prediction weighs `verified_gp_weight` of the best match; where it falls within a verified place it adds
its weight there, and the place keeps its bank frames' position and spread (the GP's mean is metres off where they are
centimetres: on the small world the heaviest component's median error fell from 0.53 to 0.36 m). The features find the
right place among their neighbours far more often than they put it first (on the campus the right place is
among them for 79 % of the test frames, first for 72 %); the geometry of the BEV says which one it is.

Map places (services/gp/map_places.py; `hyloc gp places` stores them beside the bank, `map_places` on by default
where the model holds them): places on the NDT map's open ground that no bank frame is near, each with the polar
descriptor of a BEV rendered from the map. A verified seed matches every one of them (at half resolution, the best
`map_place_candidates` again at full) and they compete with the bank's candidates on the same match distance: a
street no training session drove, which the map saw from the streets beside it, becomes a component at the place
and the match's heading. Where the bank has the place its own frames match closer than any render.

Measured on every world we have (bench/RESULTS.md, "The multimodal System 1" and "Verified places as `gp serve`'s
default"): verified, the default of `gp serve` where the bank holds descriptors; unverified, an option.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from common.config import ServiceConfig
from common.errors import ModelError
from common.geometry import quat_multiply
from common.log import get_logger
from services.gp.map_places import MapPlaces
from services.gp.polar import ColumnSpectra, PolarGrid, best_matches, polar_grid
from services.gp.turned import HALF_TURN_Z

if TYPE_CHECKING:
    from services.gp.dataset import FrameSet
    from services.gp.model import PoseNet

F64 = NDArray[np.float64]
log = get_logger("gp")


class MultimodalConfig(BaseModel):
    """How System 1 turns its prediction and the place bank into seed components (module docstring)."""

    model_config = ConfigDict(extra="forbid")
    components: int = Field(default=5, ge=1, le=16, description="K: at most this many components per seed")
    neighbours: int = Field(default=32, ge=1, description="bank entries nearest in feature space considered per query")
    temperature: float = Field(default=0.5, gt=0, description="τ: neighbour weights exp(-(d²-d₀²)/2(τ·lengthscale)²)")
    gp_weight: float = Field(default=1.0, ge=0, description="the GP prediction's weight, relative to the nearest one's")
    merge_radius_m: float = Field(default=5.0, gt=0, description="candidates closer than this to a component join it")
    min_position_std_m: float = Field(default=1.0, gt=0, description="floor of a component's position std per axis")
    bank_std_m: float = Field(default=2.0, gt=0, description="position std per axis of a place the bank alone "
                              "found (retrieval is about that good where it is right), on top of its members' scatter")
    turned_query: bool = Field(default=True, description="also query with the BEV turned 180° (a street driven the "
                               "other way in training: its match means the bank frame's heading + 180°)")
    verify: bool = Field(default=True, description="where the bank holds polar descriptors: weight the candidates by "
                         "how well the BEV's polar descriptor matches theirs at the best heading (module docstring)")
    verify_temperature: float = Field(default=0.05, gt=0, description="verified weights exp(-(d - d_min) / this), d "
                                      "the polar descriptors' distance (0 identical, 1 unrelated)")
    verified_neighbours: int = Field(default=16, ge=1, description="verify: bank entries nearest in feature space "
                                     "per query (plain and turned each)")
    ring_key_candidates: int = Field(default=50, ge=0, description="verify: also the bank frames nearest the BEV's "
                                     "ring key (the mean level per ring: the same from any heading)")
    verified_gp_weight: float = Field(default=0.3, ge=0, description="verify: the GP prediction's weight, relative "
                                      "to the best match's")
    verified_merge_radius_m: float = Field(default=3.0, gt=0, description="verify: candidates closer than this to a "
                                           "component join it (verified weights are sharp: a wider merge blurs)")
    verified_turned_query: bool = Field(default=False, description="verify: the turned query too (its network pass "
                                        "costs 1.5 ms; the ring keys find those streets already)")
    map_places: bool = Field(default=True, description="verify: also the places rendered from the NDT map that the "
                             "model file holds (hyloc gp places), every one matched at half resolution; streets "
                             "no training session drove (services/gp/map_places.py)")
    map_place_candidates: int = Field(default=20, ge=1, description="verify: map places matched again at full "
                                      "resolution, the best at half resolution")
    map_places_above: float = Field(default=0.2, ge=0, le=1, description="verify: search the map places only when "
                                    "the bank's best match is at least this far (0: always). Where the bank knows "
                                    "the place its frames match closer than any render: the bank's best match is "
                                    "under 0.2 on 79 % of the campus's test frames, and searching those changes no "
                                    "frame's heaviest component there (minor ones differ) nor recall on the campus "
                                    "or the yard (bench/RESULTS.md, fifteenth session)")

    def queries_turned(self, verified: bool) -> bool:
        """Whether a seed made this way (verified or not) needs the feature of the BEV turned 180°."""
        return self.verified_turned_query if verified else self.turned_query


class PolarConfig(BaseModel):
    """The polar descriptor a place bank stores per frame (services/gp/polar.py); 0 rings: none."""

    model_config = ConfigDict(extra="forbid")
    rings: int = Field(default=20, ge=0, description="rings of equal width out to range_m (0: store no descriptors)")
    sectors: int = Field(default=60, ge=2, description="sectors; the heading resolution is 360° / sectors")
    range_m: float = Field(default=50.0, gt=0, description="outer radius (m); the BEV's half-width is 50 m")


DEFAULT_POLAR = PolarConfig()


class GpBankConfig(ServiceConfig):
    """`hyloc gp bank`: which model gets a place bank, from which NCLT root, and how dense it is."""

    model: str = Field(default="", description="trained stage-2 model (rewritten in place unless out)")
    data: str = Field(default="", description="the NCLT root the model was trained on")
    out: str = Field(default="", description="write the model with its bank here instead (empty: in place)")
    cache: str = Field(default="", description="BEV frame cache (empty: bev_cache/ beside the model)")
    stride_m: float = Field(default=1.0, gt=0, description="one bank frame per this much travel (m)")
    yaw_stride_deg: float = Field(default=15.0, gt=0, description="... or this much turning (degrees)")
    polar: PolarConfig = Field(default_factory=PolarConfig, description="the bank frames' polar "
                               "descriptors, for verification (services/gp/polar.py)")
    progress: bool = Field(default=True, description="show progress")


@dataclass(frozen=True, eq=False)
class PlaceBank:
    """Training frames for retrieval: features (M, D) f4 (the GP's input), positions (M, 3) m and
    quaternions (M, 4) xyzw of T_map_base; optionally polar (M, rings, sectors) u8, the polar descriptors of
    their BEVs out to polar_range_m (services/gp/polar.py), for verification, and map_places, places no training
    frame is near, rendered from the NDT map on the same polar grid (stored beside the bank: state.map_places)."""

    features: NDArray[np.float32]
    positions: F64
    quaternions: F64
    polar: NDArray[np.uint8] | None = None
    polar_range_m: float = 0.0
    map_places: MapPlaces | None = None  # places rendered from the NDT map (services/gp/map_places.py)
    _sq_norms: NDArray[np.float32] = field(init=False, repr=False)  # |f_m|² (M,), once: nearest() needs it per query
    _ring_tree: cKDTree | None = field(init=False, repr=False)  # the polar descriptors' ring keys
    _spectra: ColumnSpectra | None = field(init=False, repr=False)  # theirs, once: a query transforms only itself

    def __post_init__(self) -> None:
        m = len(self.features)
        if (self.features.ndim != 2 or self.positions.shape != (m, 3) or self.quaternions.shape != (m, 4)
                or m == 0):
            raise ValueError(f"PlaceBank: expected features (M, D), positions (M, 3), quaternions (M, 4) with M > 0, "
                             f"found {self.features.shape}, {self.positions.shape}, {self.quaternions.shape}")
        if self.polar is not None and (self.polar.ndim != 3 or len(self.polar) != m or self.polar.dtype != np.uint8
                                       or self.polar.shape[2] < 2 or not self.polar_range_m > 0):
            raise ValueError(f"PlaceBank: expected polar descriptors (M = {m}, rings, sectors >= 2) u8 and a "
                             f"polar_range_m > 0, found {self.polar.shape} {self.polar.dtype}, {self.polar_range_m}")
        if self.map_places is not None and (self.polar is None
                                            or self.map_places.polar.shape[1:] != self.polar.shape[1:]):
            raise ValueError(f"PlaceBank: map places need the bank's polar descriptors of (rings, sectors) "
                             f"{None if self.polar is None else self.polar.shape[1:]}, found "
                             f"{self.map_places.polar.shape[1:]}")
        object.__setattr__(self, "_sq_norms", np.einsum("md,md->m", self.features, self.features))
        object.__setattr__(self, "_ring_tree", None if self.polar is None else cKDTree(ring_keys(self.polar)))
        object.__setattr__(self, "_spectra", None if self.polar is None else ColumnSpectra.of(self.polar, np.complex64))

    def __len__(self) -> int:
        return len(self.features)

    def state(self) -> dict[str, torch.Tensor]:
        """The tensors stored in a checkpoint's state.place_bank."""
        out = {"features": torch.from_numpy(np.ascontiguousarray(self.features, np.float32)),
               "positions": torch.from_numpy(np.ascontiguousarray(self.positions, np.float64)),
               "quaternions": torch.from_numpy(np.ascontiguousarray(self.quaternions, np.float64))}
        if self.polar is not None:
            out["polar"] = torch.from_numpy(np.ascontiguousarray(self.polar, np.uint8))
            out["polar_range_m"] = torch.tensor(float(self.polar_range_m), dtype=torch.float64)
        return out

    @staticmethod
    def from_state(state: object, name: str, feature_dim: int, map_places: object = None) -> PlaceBank:
        """The bank of a checkpoint's state.place_bank, with the places of its state.map_places when given;
        ModelError naming the file when malformed."""
        if not isinstance(state, dict) or not all(isinstance(state.get(k), torch.Tensor)
                                                  for k in ("features", "positions", "quaternions")):
            raise ModelError(f"{name}: state.place_bank: expected tensors features, positions, quaternions")
        polar, polar_range = state.get("polar"), state.get("polar_range_m")
        if polar is not None and not (isinstance(polar, torch.Tensor) and polar.dtype == torch.uint8
                                      and isinstance(polar_range, torch.Tensor) and polar_range.numel() == 1):
            raise ModelError(f"{name}: state.place_bank: expected polar as a uint8 tensor with a polar_range_m "
                             f"scalar, found {getattr(polar, 'dtype', type(polar))}, {polar_range!r}")
        places = None
        if map_places is not None:
            shape = None if polar is None else (int(polar.shape[1]), int(polar.shape[2]))
            places = MapPlaces.from_state(map_places, name, shape)
        try:
            bank = PlaceBank(state["features"].float().numpy(), state["positions"].double().numpy(),
                             state["quaternions"].double().numpy(),
                             None if polar is None else polar.numpy(),
                             0.0 if polar_range is None else float(polar_range), places)
        except ValueError as e:
            raise ModelError(f"{name}: state.place_bank: {e}") from e
        if bank.features.shape[1] != feature_dim:
            raise ModelError(f"{name}: state.place_bank: features of dimension {bank.features.shape[1]}, the model's "
                             f"are {feature_dim}")
        if not (np.all(np.isfinite(bank.features)) and np.all(np.isfinite(bank.positions))
                and np.all(np.isfinite(bank.quaternions))):
            raise ModelError(f"{name}: state.place_bank: expected finite values")
        return bank

    def polar_grid(self, pixels: int, resolution_m: float) -> PolarGrid | None:
        """The grid that makes a query's polar descriptor comparable with this bank's (None: the bank has none)."""
        if self.polar is None:
            return None
        return polar_grid(pixels, float(resolution_m), self.polar.shape[1], self.polar.shape[2], self.polar_range_m)

    def ring_nearest(self, polar: NDArray[np.uint8], k: int) -> NDArray[np.int64]:
        """The k entries whose ring keys are nearest those of a polar descriptor (rings, sectors)."""
        if self._ring_tree is None:
            raise ValueError("PlaceBank.ring_nearest: the bank holds no polar descriptors")
        k = min(k, len(self))
        return np.atleast_1d(self._ring_tree.query(ring_keys(polar), k=k)[1]).astype(np.int64)

    def verify(self, polar: NDArray[np.uint8], idx: NDArray[np.int64]) -> tuple[F64, F64]:
        """A query's polar descriptor (rings, sectors) against entries idx (K,): their best distances (K,) and the
        query's yaw relative to each (K,) rad (services.gp.polar.best_matches)."""
        if self._spectra is None:
            raise ValueError("PlaceBank.verify: the bank holds no polar descriptors")
        return best_matches(polar, self._spectra.take(idx))

    def nearest(self, f: NDArray[np.floating], k: int) -> tuple[NDArray[np.int64], F64]:
        """The k entries nearest feature f (D,): indices and feature distances, nearest first."""
        d2 = self._sq_norms - 2.0 * (self.features @ np.asarray(f, np.float32))
        d2 = d2.astype(np.float64) + float(np.dot(f, f))
        k = min(k, len(d2))
        idx = np.argpartition(d2, k - 1)[:k]
        idx = idx[np.argsort(d2[idx], kind="stable")]
        return idx.astype(np.int64), np.sqrt(np.clip(d2[idx], 0.0, None))


def ring_keys(polar: NDArray[np.uint8]) -> F64:
    """(..., rings, sectors) -> (..., rings): the mean level per ring, the same from any heading."""
    return np.asarray(polar, np.float64).mean(axis=-1)


def yaw_quaternions(yaw: NDArray[np.floating]) -> F64:
    """(K,) rad -> (K, 4) xyzw rotations about z."""
    h = 0.5 * np.asarray(yaw, np.float64)
    return np.stack([np.zeros_like(h), np.zeros_like(h), np.sin(h), np.cos(h)], axis=-1)


def bank_rows(T_map_base: F64, session: NDArray[np.int64], stride_m: float = 1.0,
              yaw_stride_deg: float = 15.0) -> NDArray[np.int64]:
    """Frames kept in the bank: per session, the first and then each one `stride_m` from the last kept
    or turned `yaw_stride_deg` from it (a robot standing still adds nothing; a turn on the spot does)."""
    keep: list[int] = []
    yaw = np.arctan2(T_map_base[:, 1, 0], T_map_base[:, 0, 0])
    last: dict[int, int] = {}
    for i in range(len(T_map_base)):
        s = int(session[i])
        j = last.get(s)
        if j is not None:
            moved = float(np.linalg.norm(T_map_base[i, :3, 3] - T_map_base[j, :3, 3]))
            turned = abs(float(np.degrees(np.angle(np.exp(1j * (yaw[i] - yaw[j]))))))
            if moved < stride_m and turned < yaw_stride_deg:
                continue
        keep.append(i)
        last[s] = i
    return np.asarray(keep, np.int64)


@dataclass(frozen=True, eq=False)
class Component:
    """One place: weight, position (3,) m, position_cov (3, 3) m², quaternion (4,) xyzw in `map`."""

    weight: float
    position: F64
    position_cov: F64
    quaternion: F64


#: candidates merged into components, heaviest first: the verified path proposes up to 83, and a lighter one
#: can move the K kept components by no more than its own weight (the greedy merge is a Python loop)
MAX_MERGED = 48
#: verified candidates lighter than this (relative to the best match) are dropped before merging
MIN_VERIFIED_WEIGHT = 1e-3


def _greedy_merge(pos: F64, w: F64, order: NDArray[np.int64], radius: float) -> tuple[list[list[int]], F64, F64]:
    """Candidates pos (N, 3) of weights w (N,), visited in `order` (heaviest first): each joins the first
    component whose members' weighted mean is within `radius`, else starts one. Returns the components' members
    (a component's first member is its heaviest), means (C, 3) and weights (C,).

    Sequential by nature (a join moves the mean the next candidate is compared with); on Python floats, since
    a numpy call per candidate and component costs more than the arithmetic of at most MAX_MERGED of them."""
    r2 = radius * radius
    P, W = pos.tolist(), w.tolist()
    members: list[list[int]] = []
    means: list[list[float]] = []
    weight: list[float] = []
    for j in order.tolist():
        x, y, z = P[j]
        wj = W[j]
        for c, m in enumerate(means):
            dx, dy, dz = m[0] - x, m[1] - y, m[2] - z
            if dx * dx + dy * dy + dz * dz < r2:
                members[c].append(j)
                weight[c] += wj
                f = wj / weight[c]  # the members' weighted mean, kept running
                m[0] += f * (x - m[0])
                m[1] += f * (y - m[1])
                m[2] += f * (z - m[2])
                break
        else:
            members.append([j])
            means.append([x, y, z])
            weight.append(wj)
    return members, np.asarray(means, np.float64).reshape(-1, 3), np.asarray(weight, np.float64)


def seed_components(gp_position: F64, gp_variance: F64, gp_quaternion: F64, feature: NDArray[np.floating],
                    bank: PlaceBank, lengthscale: float, cfg: MultimodalConfig,
                    turned_feature: NDArray[np.floating] | None = None,
                    query_polar: NDArray[np.uint8] | None = None) -> list[Component]:
    """The components of one query (module docstring), heaviest first, weights summing to 1.

    gp_position (3,) m and gp_variance (3,) m² (per axis, predictive) and gp_quaternion (4,): the GP's
    prediction; feature (D,): the query's GP feature; lengthscale: the GP kernel's (feature units);
    turned_feature (D,): the feature of the same BEV turned 180° (cfg.queries_turned), whose neighbours compete
    with the plain ones on feature distance and stand for the bank frame's pose turned by half a turn.
    query_polar (rings, sectors) u8: the BEV's polar descriptor on the bank's grid (PlaceBank.polar_grid); with
    cfg.verify and a bank that holds descriptors, the candidates are weighted by it (module docstring), and the
    bank's map places (cfg.map_places) are candidates too."""
    verified = cfg.verify and bank.polar is not None and query_polar is not None
    idx, dist = bank.nearest(feature, cfg.verified_neighbours if verified else cfg.neighbours)
    merge_radius = cfg.verified_merge_radius_m if verified else cfg.merge_radius_m
    if verified:
        assert query_polar is not None and bank.polar is not None
        parts = [idx]
        if turned_feature is not None:
            parts.append(bank.nearest(turned_feature, cfg.verified_neighbours)[0])
        if cfg.ring_key_candidates:
            parts.append(bank.ring_nearest(query_polar, cfg.ring_key_candidates))
        idx = np.unique(np.concatenate(parts))
        match, yaw = bank.verify(query_polar, idx)
        nn_pos = bank.positions[idx]
        nn_quat = quat_multiply(bank.quaternions[idx], yaw_quaternions(yaw))
        places = bank.map_places if cfg.map_places else None
        if places is not None and match.min() >= cfg.map_places_above:
            # a map place stands where it was rendered; its heading is the match's (renders face the map's +x)
            p_idx, p_match, p_yaw = places.search(query_polar, cfg.map_place_candidates)
            match = np.concatenate([match, p_match])
            nn_pos = np.concatenate([nn_pos, places.positions[p_idx]])
            nn_quat = np.concatenate([nn_quat, yaw_quaternions(p_yaw)])
        w_nn = np.exp(-(match - match.min()) / cfg.verify_temperature)
        keep = w_nn >= MIN_VERIFIED_WEIGHT  # a thousandth of the best match's weight draws no seed
        w_nn, nn_pos, nn_quat = w_nn[keep], nn_pos[keep], nn_quat[keep]
    else:
        nn_quat = bank.quaternions[idx]
        if turned_feature is not None:
            idx_t, dist_t = bank.nearest(turned_feature, cfg.neighbours)
            order = np.argsort(np.concatenate([dist, dist_t]), kind="stable")[: cfg.neighbours]
            dist = np.concatenate([dist, dist_t])[order]
            nn_quat = np.concatenate([nn_quat, quat_multiply(bank.quaternions[idx_t], HALF_TURN_Z)])[order]
            idx = np.concatenate([idx, idx_t])[order]
        tau = cfg.temperature * lengthscale
        w_nn = np.exp(-0.5 * (dist ** 2 - dist[0] ** 2) / tau ** 2)
        nn_pos = bank.positions[idx]
    pos = np.concatenate([np.asarray(gp_position, np.float64)[None], nn_pos])
    quat = np.concatenate([np.asarray(gp_quaternion, np.float64)[None], nn_quat])
    w = np.concatenate([[cfg.verified_gp_weight if verified else cfg.gp_weight], w_nn])
    gp_cov = np.diag(np.maximum(np.asarray(gp_variance, np.float64), cfg.min_position_std_m ** 2))
    bank_cov = np.eye(3) * cfg.bank_std_m ** 2
    order = np.argsort(-w, kind="stable")
    order = order[w[order] > 0][:MAX_MERGED]
    members, means, weight = _greedy_merge(pos, w, order, merge_radius)
    comps = []
    for c in np.argsort(-weight, kind="stable")[: cfg.components]:  # only the kept ones get a covariance
        mem, mean = members[c], means[c]
        weight_c = float(w[mem].sum())
        if verified and len(mem) > 1 and 0 in mem:
            # a verified place is where its bank frames are: the GP's mean agreeing with it adds weight, not
            # position (it is metres off where the bank is centimetres) nor its wide variance
            mem = [j for j in mem if j > 0]
            mean = (w[mem][:, None] * pos[mem]).sum(0) / w[mem].sum()
        ws = w[mem]
        d = pos[mem] - mean
        scatter = (ws[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / ws.sum()
        # orientation: a bank frame's true one where the component has any (retrieval is within a degree or
        # two where it is right; the quaternion branch ~6°), else the quaternion branch's
        q = quat[next((j for j in mem if j > 0), mem[0])]
        # the GP's predictive variance says how far its own mean may be off, not a retrieved place: a place
        # the bank alone found is as sure as retrieval (bank_std_m), one holding the GP's mean as the GP
        base = gp_cov if 0 in mem else bank_cov
        comps.append(Component(weight_c, mean.copy(), scatter + base, q / np.linalg.norm(q)))
    total = sum(c.weight for c in comps)
    return [Component(c.weight / total, c.position, c.position_cov, c.quaternion) for c in comps]


# ---------------------------------------------------------------------------------------------- the model file


def load_place_bank(path: str | os.PathLike[str], feature_dim: int) -> PlaceBank | None:
    """The place bank stored in a model file (None when it has none: a model trained before issue 12)."""
    from common.gp_checkpoint import load_checkpoint

    _, state = load_checkpoint(path)
    return _bank_of(state, path, feature_dim)


def _bank_of(state: dict[str, Any], path: str | os.PathLike[str], feature_dim: int) -> PlaceBank | None:
    if "place_bank" not in state:
        return None
    return PlaceBank.from_state(state["place_bank"], str(path), feature_dim, state.get("map_places"))


def load_model_and_bank(path: str | os.PathLike[str], device: str = "cpu"
                        ) -> tuple[PoseNet, dict[str, Any], PlaceBank | None]:
    """load_model and load_place_bank of one file from one read and one SHA-256 check (a model file is
    megabytes; gp serve and every evaluation worker want both)."""
    from common.gp_checkpoint import load_checkpoint
    from services.gp.train import model_from_checkpoint

    meta, state = load_checkpoint(path)
    net = model_from_checkpoint(path, meta, state, device)
    return net, meta, _bank_of(state, path, net.cfg.feature_dim)


def build_place_bank(net: PoseNet, frames: FrameSet, crop_px: int, resolution_m: float, stride_m: float = 1.0,
                     yaw_stride_deg: float = 15.0, batch: int = 128, polar: PolarConfig = DEFAULT_POLAR) -> PlaceBank:
    """The bank of `frames` (the training frames): one per stride_m of travel / yaw_stride_deg of turning, with
    the polar descriptors of their BEVs (of `resolution_m` m/px) unless `polar` has no rings."""
    from common.geometry import matrix_to_quat
    from services.gp.train import frame_features

    rows = bank_rows(frames.T_map_base, frames.session, stride_m, yaw_stride_deg)
    feats = frame_features(net, frames, rows, crop_px, torch.device("cpu"), batch).numpy().astype(np.float32)
    T = frames.T_map_base[rows]
    descs = None
    if polar.rings > 0:
        grid = polar_grid(frames.images.shape[-1], float(resolution_m), polar.rings, polar.sectors, polar.range_m)
        descs = grid.descriptors(frames.images[rows])
    return PlaceBank(feats, T[:, :3, 3].copy(), np.stack([matrix_to_quat(R) for R in T[:, :3, :3]]), descs,
                     polar.range_m if descs is not None else 0.0)


def add_place_bank(path: str | os.PathLike[str], bank: PlaceBank, about: dict[str, Any],
                   out: str | os.PathLike[str] | None = None) -> str:
    """Rewrite the model file `path` (or write `out`) with `bank` in state.place_bank and `about` (how it was
    built) in meta.place_bank; the SHA-256 covers both. Returns the new SHA-256."""
    from common.gp_checkpoint import load_checkpoint, save_checkpoint

    meta, state = load_checkpoint(path)
    if "map_places" in state:  # kept, but they were placed away from the bank they were built beside
        log.warning("%s: its map places were built beside its previous place bank: run `hyloc gp places` again "
                    "(they keep at least min_bank_m from the bank's frames)", path)
    state["place_bank"] = bank.state()
    meta["place_bank"] = {**about, "frames": len(bank), "feature_dim": int(bank.features.shape[1]),
                          "polar": None if bank.polar is None else {"rings": int(bank.polar.shape[1]),
                                                                    "sectors": int(bank.polar.shape[2]),
                                                                    "range_m": bank.polar_range_m}}
    return save_checkpoint(out if out is not None else path, meta, state)


@torch.no_grad()
def frame_components(net: PoseNet, images: NDArray[np.uint8], crop_px: int, bank: PlaceBank,
                     cfg: MultimodalConfig, resolution_m: float, batch: int = 64) -> list[list[Component]]:
    """The components of every BEV of images (N, S, S) u8 of `resolution_m` m/px, as serving makes them (centre
    crop, the GP's prediction, the turned query and the verification when cfg says so), batched: for the
    evaluation of System 1."""
    from services.gp.dataset import centre_crop

    out: list[list[Component]] = []
    ls = net.lengthscale
    grid = bank.polar_grid(images.shape[-1], resolution_m) if cfg.verify else None
    for a in range(0, len(images), batch):
        img = images[a:a + batch]
        x = np.ascontiguousarray(centre_crop(img, crop_px))
        pred = net.predict(torch.from_numpy(x)[:, None], with_features=True)
        turned = None
        if cfg.queries_turned(grid is not None):
            xt = np.ascontiguousarray(centre_crop(np.ascontiguousarray(np.rot90(img, 2, axes=(1, 2))), crop_px))
            turned = net.features(torch.from_numpy(xt)[:, None])[0].numpy()
        assert pred.variance is not None and pred.features is not None
        pos, var = pred.position.double().numpy(), pred.variance.double().numpy()
        q, f = pred.quaternion.double().numpy(), pred.features.numpy()
        descs = None if grid is None else grid.descriptors(img)
        for i in range(len(img)):
            out.append(seed_components(pos[i], var[i], q[i] / np.linalg.norm(q[i]), f[i], bank, ls, cfg,
                                       None if turned is None else turned[i], None if descs is None else descs[i]))
    return out
