"""The BEV renderer pinned by golden images (DESIGN §7 bev: one renderer, used by the node and by training).

A small deterministic scene (tests/support/bev_scene.py: ground, a wall 20 m ahead, a box behind-left, a
pole to the right) seen from 4 poses of a short drive, accumulated by BevAccumulator, must give the
committed PNGs pixel for pixel. A change of the renderer that alters them changes every trained model's
input: regenerate them only on purpose,

    HYLOC_REGEN_GOLDEN=1 .venv/bin/pytest tests/test_bev_golden.py
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from services.bev.config import BevConfig, Preset
from services.bev.core import BevAccumulator, render_bev
from tests.support.bev_scene import drive_poses, read_png_gray, scan_from, scene_points_odom, write_png_gray

GOLDEN = Path(__file__).parent / "fixtures" / "golden"
REGEN = os.environ.get("HYLOC_REGEN_GOLDEN") == "1"


def scene_image(cfg: BevConfig) -> np.ndarray:
    world = scene_points_odom()
    acc = BevAccumulator(cfg)
    for i, T in enumerate(drive_poses(4)):
        res = acc.update(1_326_030_975_000_000_000 + i * 100_000_000, scan_from(T, world), T)
    assert res.n_scans == 4 and not res.window_reset
    return res.image


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_scene_matches_the_golden_png(preset: Preset) -> None:
    path = GOLDEN / f"bev_scene_{preset}.png"
    img = scene_image(BevConfig(preset=preset))
    if REGEN:
        write_png_gray(path, img)
    assert path.is_file() and path.stat().st_size < 8192, f"{path}: run HYLOC_REGEN_GOLDEN=1 once"
    golden = read_png_gray(path)
    assert golden.shape == img.shape
    np.testing.assert_array_equal(img, golden)
    # what the scene must look like, independently of the file: the wall (20 m ahead of the first pose,
    # 17 m + ahead of the last) is a band of level-~76 pixels above the centre; ground is level ~39
    c = img.shape[0] // 2
    res = 100.0 / img.shape[0]
    wall_row = c - round(17.0 / res)
    assert img[wall_row - 3:wall_row + 3, c - 2:c + 2].max() == 1 + int((2.5 + 2.0) * 25.4)
    values, counts = np.unique(img[img > 0], return_counts=True)
    assert values[np.argmax(counts)] == 1 + int(1.5 * 25.4)  # most pixels are ground (z = −0.5 m)


def test_orientation_forward_is_up_left_is_left() -> None:
    cfg = BevConfig()
    c = cfg.pixels // 2
    ahead = render_bev(np.array([[10.0, 0.1, 1.0]], np.float32), cfg)
    left = render_bev(np.array([[0.1, 10.0, 1.0]], np.float32), cfg)
    (r, col), = np.argwhere(ahead)
    assert r < c - 10 and c - 1 <= col <= c  # above the centre, on the centre column
    (r, col), = np.argwhere(left)
    assert col < c - 10 and c - 1 <= r <= c  # left of the centre, on the centre row


def test_png_round_trip(tmp_path: Path) -> None:
    img = np.random.default_rng(0).integers(0, 256, (7, 5), dtype=np.uint8)
    write_png_gray(tmp_path / "x.png", img)
    np.testing.assert_array_equal(read_png_gray(tmp_path / "x.png"), img)
    import matplotlib.image  # an independent reader agrees: greyscale scaled to [0, 1]

    np.testing.assert_array_equal(np.round(matplotlib.image.imread(tmp_path / "x.png") * 255).astype(np.uint8), img)
