"""Candidate poses and footprint tests of the layout-aware sampler."""

import math

import numpy as np

from ovmm.world.env import ROBOT_FOOTPRINT
from ovmm.world.geometry import BasePose
from ovmm.world.kitchen import build_kitchen
from ovmm.world.sampler import collision_free, layout_aware_candidates, nearest_free_pose


def test_nearest_free_pose_moves_a_colliding_pose_out_by_the_least_distance():
    k = build_kitchen(0, 0)
    fixture = k.fixtures_of("drawer")[0]
    cands = layout_aware_candidates(fixture, k.occupancy, ROBOT_FOOTPRINT, np.random.default_rng(0), 8)
    assert len(cands) and collision_free(cands, k.occupancy, ROBOT_FOOTPRINT).all()
    free = BasePose.from_array(cands[0])
    assert nearest_free_pose(free, k.occupancy, ROBOT_FOOTPRINT, 0.3) == (free, 0.0)
    h = fixture.facing_heading_rad
    # 0.25 m further into the counter than a free pose: the base collides
    inside = BasePose(free.x_m + 0.25 * math.cos(h), free.y_m + 0.25 * math.sin(h), free.heading_rad)
    if collision_free(inside.as_array()[None], k.occupancy, ROBOT_FOOTPRINT)[0]:
        inside = BasePose(free.x_m + 0.5 * math.cos(h), free.y_m + 0.5 * math.sin(h), free.heading_rad)
    assert not collision_free(inside.as_array()[None], k.occupancy, ROBOT_FOOTPRINT)[0]
    moved, d = nearest_free_pose(inside, k.occupancy, ROBOT_FOOTPRINT, 0.6)
    assert moved is not None and collision_free(moved.as_array()[None], k.occupancy, ROBOT_FOOTPRINT)[0]
    assert moved.heading_rad == inside.heading_rad and 0 < d <= 0.6
    assert math.isclose(math.hypot(moved.x_m - inside.x_m, moved.y_m - inside.y_m), d, abs_tol=1e-9)
    # no free pose nearer: every grid point closer than d collides
    step = 0.02
    for ix in range(-int(d / step), int(d / step) + 1):
        for iy in range(-int(d / step), int(d / step) + 1):
            r = math.hypot(ix * step, iy * step)
            if 0 < r < d - 1e-9:
                p = np.array([[inside.x_m + ix * step, inside.y_m + iy * step, inside.heading_rad]])
                assert not collision_free(p, k.occupancy, ROBOT_FOOTPRINT)[0]
    assert nearest_free_pose(inside, k.occupancy, ROBOT_FOOTPRINT, 0.01) == (None, math.inf)
