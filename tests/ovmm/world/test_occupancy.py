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


def test_footprints_collide_answers_as_the_sampled_test_pose_by_pose():
    # The distance-field shortcut may only skip poses the sampled test finds free: compare both
    # on random poses over and around the map (blocked, free, near edges, outside).
    rng = np.random.default_rng(0)
    for layout in (0, 6):
        kitchen = build_kitchen(layout, 0)
        occ = kitchen.occupancy
        x0, x1, y0, y1 = kitchen.bounds_m
        poses = [BasePose(*rng.uniform([x0 - 0.3, y0 - 0.3, -math.pi], [x1 + 0.3, y1 + 0.3, math.pi]))
                 for _ in range(300)]
        for clearance_m in (0.0, 0.1):
            fp = ROBOT_FOOTPRINT.inflated(clearance_m)
            points = fp.sample_points_base(occ.resolution_m / 4)
            reference = [bool(occ.occupied_points(p.to_world(points)).any()) for p in poses]
            got = occ.footprints_collide(poses, ROBOT_FOOTPRINT, clearance_m)
            assert got.tolist() == reference
            assert 0 < sum(reference) < len(poses)  # both answers occur
    assert occ.footprints_collide([], ROBOT_FOOTPRINT).shape == (0,)
