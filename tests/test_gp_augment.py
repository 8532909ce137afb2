"""The reversed-view augmentation: a 180 deg turn with the matching pose, drawn only when asked for."""

from __future__ import annotations

import math

import numpy as np

from services.bev.config import BevConfig
from services.gp.augment import crop_rotate, moved_pose, random_view
from tests.test_gp_synth import pose, render_at, world_points


def test_reversed_view_is_the_street_seen_the_other_way() -> None:
    """A crop turned by pi equals the BEV rendered at the robot's pose turned by pi, and its yaw moves by pi."""
    world = world_points(2)
    T = pose(58.0, 61.0, 0.3)
    full = render_at(world, T, BevConfig(size_m=80.0, resolution_m=1.0, z_min_m=-1.0, z_max_m=7.0,
                                         min_range_m=0.0, max_range_m=60.0))
    T_rev = moved_pose(T, (2.0, -3.0), math.pi)
    got = crop_rotate(full, 1.0, 40, (2.0, -3.0), math.pi)
    want = render_at(world, T_rev)
    assert float(np.mean((got > 0) == (want > 0))) > 0.97
    yaw = math.atan2(T_rev[1, 0], T_rev[0, 0])
    wrapped = (yaw - (0.3 + math.pi) + math.pi) % (2 * math.pi) - math.pi
    assert abs(wrapped) < 1e-9, f"yaw {yaw} is not the original 0.3 turned by pi"

    # the position moves by R_map_base @ offset only: the turn is about the crop's own centre
    assert np.allclose(T_rev[:2, 3], T[:2, 3] + T[:2, :2] @ np.array([2.0, -3.0]))


def test_reverse_probability_sets_the_share_of_reversed_views() -> None:
    rng = np.random.default_rng(4)
    angles = np.array([random_view(rng, 200, 150, 0.5, math.radians(10), 0.3)[1] for _ in range(4000)])
    reversed_ = np.abs(angles) > math.pi / 2
    assert 0.27 < reversed_.mean() < 0.33, f"{reversed_.mean():.3f} of views reversed, asked for 0.3"
    assert np.all(np.abs(angles[reversed_] - math.pi) <= math.radians(10) + 1e-12)
    assert np.all(np.abs(angles[~reversed_]) <= math.radians(10) + 1e-12)


def test_reverse_off_keeps_the_random_stream_of_older_runs() -> None:
    """No extra draw when the option is off: a model trained before it existed trains to the same bytes."""
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    views_off = [random_view(a, 200, 150, 0.5, 0.2, 0.0) for _ in range(50)]
    views_old = [random_view(b, 200, 150, 0.5, 0.2) for _ in range(50)]
    assert views_off == views_old
    assert a.random() == b.random()
