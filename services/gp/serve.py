"""Serving System 1 (DESIGN §4 gp/seed, §7 gp): one BEV image in, the fields of one PoseSeed out.

Pure: no Zenoh, no files, no clock. The node loads the model (services.gp.train.load_model), sets the
torch threads, times each call and publishes; this module only turns an image into a seed.

- Preprocessing is the evaluation's: the centre crop of services.gp.dataset.centre_crop at the
  checkpoint's crop_px, as a (N, 1, crop, crop) uint8 tensor (`model_input`), then PoseNet.predict
  (eval mode, fast_pred_var; the network scales uint8 to [0, 1] itself).
- A BEV is served only when its geometry (pixels, resolution, size, z window) is the one the model was
  trained on (the checkpoint's `bev_config`): anything else is a different image and gives a
  confident wrong answer, so it is refused with ModelError.
- position_cov = diag of the GP's per-axis predictive variance (m²). The model predicts no rotation
  variance, so orientation_cov = diag of the configured roll/pitch/yaw σ² (default DESIGN §7's
  0.0225, 0.0225, 0.25 rad²).

Bad input (issue 11): serving is stateless, one BEV -> one seed. A BEV of another geometry (a NaN or infinite
geometry field never decodes) and a prediction that is not finite (a NaN position or variance, a zero
quaternion: no seed would be valid) are refused with ModelError, which the node counts and logs. An empty BEV
(all 0: an empty window) is served: the GP's variance says how little it shows. Duplicate and out-of-order BEVs
are served like any (the same BEV gives the same seed again; mcl keeps one seed per scan stamp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import Field

from common.config import ServiceConfig
from common.errors import ModelError
from common.log import get_logger
from common.messages import BevImage, PoseSeed, SeedComponent
from services.gp.dataset import centre_crop
from services.gp.model import PoseNet
from services.gp.multimodal import Component, MultimodalConfig, PlaceBank, seed_components
from services.gp.turned import choose_turned, split_batch, turn_images

log = get_logger("gp")

#: DESIGN §7: the paper's orientation σ² for seeds, roll = pitch = 0.0225, yaw = 0.25 (rad²)
ORIENTATION_VAR_RAD2 = (0.0225, 0.0225, 0.25)


class GpServeConfig(ServiceConfig):
    """`hyloc gp serve`: which model, which map to check it against, and how the node runs it."""

    model: str = Field(default="", description="GP model checkpoint (hyloc gp train -o MODEL)")
    map: str = Field(default="", description="NDT map whose world_id the model must have (empty: no check)")
    threads: int = Field(default=1, ge=1, description="torch CPU threads (1: the evaluation's single-thread figure)")
    queue: int = Field(default=64, ge=1, description="BEVs queued while a prediction runs (more: dropped, counted)")
    orientation_var_rad2: list[float] = Field(
        default_factory=lambda: list(ORIENTATION_VAR_RAD2), min_length=3, max_length=3,
        description="roll, pitch, yaw variance of every seed (rad²): the model predicts no rotation variance")
    multimodal: bool | None = Field(default=None, description="seeds with up to K components: the GP's prediction "
                                    "and the places the model's place bank retrieves (PoseSeed version 2, issue 12); "
                                    "null: when the bank holds polar descriptors (verified places, the better seeds "
                                    "on every world measured), else the GP's prediction alone")
    components: MultimodalConfig = Field(default_factory=MultimodalConfig,
                                         description="how the multimodal seed's components are made")
    turned_choice: bool = Field(default=False, description="also predict on the BEV turned 180° and serve whichever "
                                "prediction the GP is more certain of, its heading turned back (services.gp.turned: "
                                "streets driven the other way round; twice the network's work)")


@dataclass(frozen=True)
class BevGeometry:
    """What makes two BEV images comparable: side in pixels, m/px, window side (m), z window (m)."""

    pixels: int
    resolution_m: float
    size_m: float
    z_min_m: float
    z_max_m: float

    @classmethod
    def of_model(cls, meta: dict[str, Any], name: str) -> BevGeometry:
        """The geometry in a checkpoint's `bev_config` (ModelError naming the model when absent)."""
        bev: Any = meta.get("bev_config")
        try:
            res, size = float(bev["resolution_m"]), float(bev["size_m"])
            return cls(round(size / res), res, size, float(bev["z_min_m"]), float(bev["z_max_m"]))
        except (TypeError, KeyError, ValueError, ZeroDivisionError) as e:
            raise ModelError(f"{name}: expected a bev_config with resolution_m, size_m, z_min_m, z_max_m in the "
                             f"model's metadata, found {bev!r}") from e

    def describe(self) -> str:
        return (f"{self.pixels}x{self.pixels} px at {self.resolution_m:g} m/px ({self.size_m:g} m), "
                f"z {self.z_min_m:g}..{self.z_max_m:g} m")


def model_input(images: NDArray[np.uint8], crop_px: int) -> torch.Tensor:
    """(N, S, S) u8 BEVs -> (N, 1, crop_px, crop_px) u8 tensor: the centre crop the evaluation predicts on
    (services.gp.train.predict_frames does the same two steps inline)."""
    return torch.from_numpy(np.ascontiguousarray(centre_crop(images, crop_px)))[:, None]


@dataclass(frozen=True)
class SeedFields:
    """One seed in `map`: position (3,) m, position_cov (3, 3) m², quaternion (4,) xyzw, orientation_cov
    (3, 3) rad² over roll/pitch/yaw, the model's world_id, and the scan the BEV was computed from."""

    source_stamp_ns: int
    position: NDArray[np.float64]
    position_cov: NDArray[np.float64]
    quaternion: NDArray[np.float64]
    orientation_cov: NDArray[np.float64]
    world_id: str
    components: tuple[Component, ...] = ()  # multimodal: heaviest first (the top-level fields are the first's)

    def message(self, latency_ms: float) -> PoseSeed:
        """The PoseSeed (stamped with the scan's stamp: message stamps are sensor time)."""
        if not self.components:
            return PoseSeed(stamp_ns=self.source_stamp_ns, source_stamp_ns=self.source_stamp_ns,
                            position=self.position, position_cov=self.position_cov, quaternion=self.quaternion,
                            orientation_cov=self.orientation_cov, world_id=self.world_id,
                            latency_ms=float(latency_ms))
        comps = tuple(SeedComponent(weight=c.weight, position=c.position, position_cov=c.position_cov,
                                    quaternion=c.quaternion, orientation_cov=self.orientation_cov)
                      for c in self.components)
        return PoseSeed.from_components(stamp_ns=self.source_stamp_ns, source_stamp_ns=self.source_stamp_ns,
                                        components=comps, world_id=self.world_id, latency_ms=float(latency_ms))


class SeedPredictor:
    """A loaded stage-2 PoseNet and its checkpoint metadata -> seeds for BEVs of the model's geometry.

    `name` (the model file) only labels errors. Batch 1 per call; torch threads are the caller's.
    """

    def __init__(self, net: PoseNet, meta: dict[str, Any], name: str = "GP model",
                 orientation_var_rad2: tuple[float, ...] | list[float] = ORIENTATION_VAR_RAD2,
                 multimodal: MultimodalConfig | None = None, bank: PlaceBank | None = None,
                 turned_choice: bool = False) -> None:
        if net.stage != 2:
            raise ModelError(f"{name}: expected a stage-2 model (the SVGP gives the seed's covariance), found a "
                             f"stage-{net.stage} checkpoint: finish `hyloc gp train` first")
        world = meta.get("world_id")
        if not isinstance(world, str) or not world:
            raise ModelError(f"{name}: expected a world_id string in the model's metadata, found {world!r}")
        var = np.asarray(orientation_var_rad2, np.float64)
        if var.shape != (3,) or not np.all(np.isfinite(var)) or np.any(var <= 0):
            raise ModelError(f"{name}: orientation variances must be 3 positive numbers (roll, pitch, yaw rad²), "
                             f"found {list(orientation_var_rad2)}")
        self.net, self.meta, self.name = net.eval(), meta, name
        self.world_id: str = world
        self.geometry = BevGeometry.of_model(meta, name)
        try:
            self.crop_px = int(meta["config"]["crop_px"])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelError(f"{name}: expected config.crop_px in the model's metadata") from e
        if self.crop_px > self.geometry.pixels or (self.geometry.pixels - self.crop_px) % 2:
            raise ModelError(f"{name}: crop_px {self.crop_px} does not fit centred in its own "
                             f"{self.geometry.pixels} px BEV")
        self.orientation_cov = np.diag(var)
        self.complete = bool(meta.get("complete", False))
        if multimodal is not None and bank is None:
            raise ModelError(f"{name}: multimodal seeds need the model's place bank, and this model has none "
                             f"(add one: hyloc gp bank --model {name} --data DIR)")
        self.multimodal, self.bank = multimodal, bank if multimodal is not None else None
        self.polar_grid = None
        if self.multimodal is not None and self.bank is not None and self.multimodal.verify:
            self.polar_grid = self.bank.polar_grid(self.geometry.pixels, self.geometry.resolution_m)
            if self.polar_grid is None:
                log.warning("%s: its place bank holds no polar descriptors, so multimodal seeds are not verified "
                            "(rebuild the bank: hyloc gp bank --model %s --data DIR)", name, name)
        self.turned_choice = turned_choice
        self.lengthscale = net.lengthscale

    def require_world(self, world_id: str, what: str) -> None:
        """ModelError unless the model is of `world_id` (`what` names the artifact it came from)."""
        if world_id != self.world_id:
            raise ModelError(f"{self.name}: model of world {self.world_id!r}, but {what} is of world {world_id!r} "
                             "(expected the same world: train the model on the map's dataset and split)")

    def check_geometry(self, shape: tuple[int, ...], resolution_m: float, size_m: float, z_min_m: float,
                       z_max_m: float, where: str = "BEV") -> None:
        """ModelError unless a BEV of this shape and geometry is what the model was trained on."""
        g = self.geometry
        found = BevGeometry(shape[-1] if len(shape) == 2 else -1, resolution_m, size_m, z_min_m, z_max_m)
        same = (tuple(shape) == (g.pixels, g.pixels)
                and all(math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9) for a, b in
                        ((resolution_m, g.resolution_m), (size_m, g.size_m), (z_min_m, g.z_min_m),
                         (z_max_m, g.z_max_m))))
        if not same:
            raise ModelError(f"{where}: expected the model's BEV geometry {g.describe()} ({self.name}), found "
                             f"shape {tuple(shape)}, {found.resolution_m:g} m/px ({found.size_m:g} m), "
                             f"z {found.z_min_m:g}..{found.z_max_m:g} m")

    def predict(self, image: NDArray[np.uint8], *, resolution_m: float, size_m: float, z_min_m: float,
                z_max_m: float, source_stamp_ns: int) -> SeedFields:
        """One BEV (H, W) u8 -> its seed (ModelError when its geometry is not the model's)."""
        self.check_geometry(image.shape, resolution_m, size_m, z_min_m, z_max_m, f"BEV of scan {source_stamp_ns}")
        img = np.asarray(image, np.uint8)
        turned_bank = (self.multimodal is not None and self.bank is not None
                       and self.multimodal.queries_turned(self.polar_grid is not None))
        turned = turned_bank or self.turned_choice
        # the turned BEV rides in the same forward pass (a batch of 2 costs less than two of 1)
        batch = np.stack([img, turn_images(img)]) if turned else img[None]
        both = self.net.predict(model_input(batch, self.crop_px), with_features=self.bank is not None)
        if both.variance is None or both.latent_variance is None:  # a stage-2 net has them; a net changed since?
            raise ModelError(f"{self.name}: the model gave no GP variance (expected a stage-2 model)")
        plain, turned_pred = split_batch(both, 1) if turned else (both, None)
        pred = choose_turned(plain, turned_pred)[0] if self.turned_choice and turned_pred is not None else plain
        assert pred.variance is not None  # both halves of `both` carry it
        q = pred.quaternion[0].double().numpy()
        position, variance = pred.position[0].double().numpy(), pred.variance[0].double().numpy()
        q_norm = float(np.linalg.norm(q))
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(variance)) and np.all(variance >= 0)
                and math.isfinite(q_norm) and q_norm > 1e-9):
            raise ModelError(f"{self.name}: the prediction for the BEV of scan {source_stamp_ns} is not a valid seed "
                             f"(expected finite position and variance >= 0 and a non-zero quaternion, found position "
                             f"{position}, variance {variance}, quaternion norm {q_norm:.3g})")
        comps: tuple[Component, ...] = ()
        if self.bank is not None and self.multimodal is not None and plain.features is not None:
            turned_feature = turned_pred.features if turned_bank and turned_pred is not None else None
            comps = tuple(seed_components(position, variance, q / q_norm, plain.features[0].numpy(), self.bank,
                                          self.lengthscale, self.multimodal,
                                          None if turned_feature is None else turned_feature[0].numpy(),
                                          None if self.polar_grid is None else self.polar_grid.descriptors(img)))
        top = comps[0] if comps else None
        return SeedFields(source_stamp_ns=int(source_stamp_ns), position=position if top is None else top.position,
                          position_cov=np.diag(variance) if top is None else top.position_cov,
                          quaternion=q / q_norm if top is None else top.quaternion,
                          orientation_cov=self.orientation_cov.copy(), world_id=self.world_id, components=comps)

    def predict_bev(self, msg: BevImage) -> SeedFields:
        """The seed of a BevImage message (its source_stamp_ns carried over)."""
        return self.predict(msg.image, resolution_m=msg.resolution_m, size_m=msg.size_m, z_min_m=msg.z_min_m,
                            z_max_m=msg.z_max_m, source_stamp_ns=msg.source_stamp_ns)
