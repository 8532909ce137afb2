"""Crop and rotation augmentation of BEV images with the matching pose change (DESIGN §7 gp).

A BEV is centred on the robot, rows along -x (forward up), columns along -y (left left), `res_m`
metres per pixel. A crop whose centre lies at o = (o_x, o_y) in `base_link`, turned by phi about z,
is exactly the BEV a virtual robot at T_map_base' = T_map_base @ [Rz(phi) | (o_x, o_y, 0)] would see
(the scans were superimposed in base_link, so only the robot's position and yaw in the image move):
its label moves by R_map_base o in the map frame and its yaw by phi. Rotation matters beyond crops:
crops alone never show a street from a direction it was not driven in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def pixel_to_base(rows: NDArray[np.float64], cols: NDArray[np.float64], size_px: int, res_m: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centres of pixels (row, col) of a size_px square BEV -> (x, y) in base_link, metres."""
    half = size_px / 2.0
    return (half - rows - 0.5) * res_m, (half - cols - 0.5) * res_m


def crop_rotate(image: NDArray[np.uint8], res_m: float, crop_px: int, offset_m: tuple[float, float],
                angle_rad: float) -> NDArray[np.uint8]:
    """The (crop_px, crop_px) view of `image` (S, S) centred at `offset_m` in base_link, turned by angle_rad.

    Nearest-neighbour (height values are kept, not blended); outside the source image is 0 (empty).
    With angle 0 and an offset of whole pixels it is an exact slice.
    """
    s = image.shape[0]
    r, c = np.meshgrid(np.arange(crop_px, dtype=np.float64), np.arange(crop_px, dtype=np.float64), indexing="ij")
    ux, uy = pixel_to_base(r, c, crop_px, res_m)
    ca, sa = np.cos(angle_rad), np.sin(angle_rad)
    vx = offset_m[0] + ca * ux - sa * uy
    vy = offset_m[1] + sa * ux + ca * uy
    # inverse of pixel_to_base: pixel r spans [r, r + 1) of s/2 - x/res, so floor picks the nearest centre
    ri = np.floor(s / 2.0 - vx / res_m).astype(np.int64)
    ci = np.floor(s / 2.0 - vy / res_m).astype(np.int64)
    ok = (ri >= 0) & (ri < s) & (ci >= 0) & (ci < s)
    out = np.zeros((crop_px, crop_px), dtype=np.uint8)
    out[ok] = image[ri[ok], ci[ok]]
    return out


def moved_pose(T_map_base: NDArray[np.float64], offset_m: tuple[float, float], angle_rad: float
               ) -> NDArray[np.float64]:
    """T_map_base @ [Rz(angle) | (offset, 0)]: the virtual robot the crop shows, (4, 4)."""
    ca, sa = np.cos(angle_rad), np.sin(angle_rad)
    M = np.eye(4)
    M[:2, :2] = [[ca, -sa], [sa, ca]]
    M[0, 3], M[1, 3] = offset_m
    out: NDArray[np.float64] = T_map_base @ M
    return out


def random_view(rng: np.random.Generator, size_px: int, crop_px: int, res_m: float, max_rotation_rad: float,
                reverse_probability: float = 0.0) -> tuple[tuple[float, float], float]:
    """A random crop centre (whole pixels, within the margin of the source image) and turn angle.

    With probability `reverse_probability` the view is also turned by pi: the street as seen driving it the
    other way round (the lidar sees all around; only the window's trail and the occlusions differ), which a
    uniform +-180 deg turn would also give but spread over every angle a test robot never drives at.
    No draw is made for an option that is off, so runs without it keep their random stream.
    """
    margin = (size_px - crop_px) // 2
    dr, dc = rng.integers(-margin, margin + 1, size=2)
    angle = float(rng.uniform(-max_rotation_rad, max_rotation_rad)) if max_rotation_rad > 0 else 0.0
    if reverse_probability > 0 and rng.random() < reverse_probability:
        angle += np.pi
    # a crop shifted by +dr rows (down the image) is centred further back: x = -dr * res
    return (-float(dr) * res_m, -float(dc) * res_m), angle
