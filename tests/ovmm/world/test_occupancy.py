import math

import numpy as np

from ovmm.world.env import ROBOT_FOOTPRINT
from ovmm.world.geometry import BasePose
from ovmm.world.kitchen import build_kitchen
from ovmm.world.occupancy import OccupancyMap


def test_box_rasterisation_and_footprint_check():
    occ = OccupancyMap.from_boxes((0, 4, 0, 3), [(2.0, 1.5, 0.2, 0.2, 0.0)], 0.02)
    assert occ.shape == (150, 200)
    assert occ.occupied_points(np.array([[2.0, 1.5]]))[0]
    assert not occ.occupied_points(np.array([[1.0, 1.0]]))[0]
    assert occ.occupied_points(np.array([[-0.1, 1.0]]))[0]  # outside the map counts as occupied
    far = BasePose(0.8, 1.5, 0.0)
    near = BasePose(1.5, 1.5, 0.0)  # front edge at x = 1.86, box starts at 1.8
    assert not occ.footprint_collides(far, ROBOT_FOOTPRINT)
    assert occ.footprint_collides(near, ROBOT_FOOTPRINT)
    assert occ.footprint_collides(BasePose(1.2, 1.5, 0.0), ROBOT_FOOTPRINT, clearance_m=0.3)


def test_distance_field_is_a_lower_bound():
    occ = OccupancyMap.from_boxes((0, 4, 0, 4), [(2.0, 2.0, 0.1, 0.1, 0.0)], 0.02)
    row, col = occ.world_to_cell(np.array([[3.0, 2.0]]))[0]
    d = occ.distance_field_m[row, col]
    assert d <= 0.9 + 1e-9 and d > 0.8


def test_circle_cover_contains_rectangle():
    centres, r = ROBOT_FOOTPRINT.cover_circles(3)
    pts = ROBOT_FOOTPRINT.sample_points_base(0.01)
    dist = np.min(np.linalg.norm(pts[:, None, :] - centres[None], axis=2), axis=1)
    assert np.all(dist <= r + 1e-9)


def test_kitchen_map_blocks_counters_and_frees_the_middle():
    k = build_kitchen(0, 0)
    occ = k.occupancy
    assert occ.resolution_m == 0.02
    w, d = k.room_m
    assert not occ.occupied_points(np.array([[w / 2, d / 2]]))[0]
    for f in k.fixtures_of("drawer"):
        run = k.runs[f.run]
        inside = run.point_world(run.module_centres_m[f.module], 0.3)
        assert occ.occupied_points(np.array([inside]))[0]
    assert math.isclose(occ.bounds_m[1], w, abs_tol=0.02)
