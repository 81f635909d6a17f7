"""Base path planner tests that do not take the planner's word for anything.

Every returned pose is re-checked with the map's exact footprint test, paths must start and end
at the requested poses, and consecutive poses must be close enough that checking them means
checking the path.
"""

import math
from itertools import pairwise

import numpy as np
import pytest

from nav.planner import (
    PLANNERS,
    PlanResult,
    PlanStatus,
    make_planner,
    plan_base_path,
)
from nav.settings import OmplPlannerSettings, PlannerSettings
from ovmm.world.geometry import BasePose, wrap_angle
from ovmm.world.occupancy import Footprint, OccupancyMap

FOOTPRINT = Footprint(x_min_m=-0.34, x_max_m=0.36, y_min_m=-0.25, y_max_m=0.25)
BOUNDS_M = (0.0, 6.0, 0.0, 6.0)
CONFIG = OmplPlannerSettings()
# Farthest point of the (uninflated) footprint from the base pivot.
REACH_M = max(math.hypot(x, y) for x, y in FOOTPRINT.corners_base())


@pytest.fixture(scope="module")
def open_floor():
    return OccupancyMap.from_boxes(BOUNDS_M, [])


@pytest.fixture(scope="module")
def wall_with_gap():
    # A 0.2 m thick wall at x = 3 with a 1 m gap for y in [2.5, 3.5].
    return OccupancyMap.from_boxes(
        BOUNDS_M, [(3.0, 1.25, 0.1, 1.25, 0.0), (3.0, 4.75, 0.1, 1.25, 0.0)]
    )


@pytest.fixture(scope="module")
def clutter():
    """Nine random boxes, one per 2 m cell, each kept within 0.6 m of its cell's centre.

    That leaves corridors at least 0.8 m wide between boxes (the robot is 0.6 m wide with its
    clearance), so the free space is connected and every query has an answer.
    """
    rng = np.random.default_rng(7)
    boxes = []
    for cx_m in (1.0, 3.0, 5.0):
        for cy_m in (1.0, 3.0, 5.0):
            yaw_rad = rng.uniform(0.0, math.pi)
            c, s = abs(math.cos(yaw_rad)), abs(math.sin(yaw_rad))
            jx_m, jy_m = rng.uniform(-0.1, 0.1, size=2)
            hx_m, hy_m = rng.uniform(0.2, 0.6, size=2)
            scale = min(
                1.0,
                (0.6 - abs(jx_m)) / (c * hx_m + s * hy_m),
                (0.6 - abs(jy_m)) / (s * hx_m + c * hy_m),
            )
            boxes.append((cx_m + jx_m, cy_m + jy_m, scale * hx_m, scale * hy_m, yaw_rad))
    return OccupancyMap.from_boxes(BOUNDS_M, boxes)


@pytest.fixture(scope="module")
def clutter_planner(clutter):
    return make_planner(CONFIG, clutter, FOOTPRINT)


def wrapped(pose):
    """The pose the path must start or end at: the same floats, heading wrapped only if needed."""
    if -math.pi <= pose.heading_rad < math.pi:
        return pose
    return BasePose(pose.x_m, pose.y_m, wrap_angle(pose.heading_rad))


def sample_free_pose(occupancy, rng, margin_m):
    """A pose whose footprint clears every obstacle by ``margin_m`` on the exact check."""
    while True:
        pose = BasePose(*rng.uniform([0.3, 0.3, -math.pi], [5.7, 5.7, math.pi]))
        if not occupancy.footprint_collides(pose, FOOTPRINT, margin_m):
            return pose


def acceptance_margin_m(planner, occupancy):
    # The exact check samples at a quarter cell, so it can miss an occupied sliver that thin.
    return CONFIG.clearance_m + planner.safety_margin_m + occupancy.resolution_m / 4


def assert_valid_path(result: PlanResult, occupancy, start, goal, config=CONFIG):
    assert result.path, result.reason
    assert result.path[0] == wrapped(start)
    if result.status is PlanStatus.EXACT:
        assert result.path[-1] == wrapped(goal)
    else:
        assert result.path[-1] != wrapped(goal)
    for pose in result.path:
        assert -math.pi <= pose.heading_rad < math.pi
        assert not occupancy.footprint_collides(pose, FOOTPRINT, config.clearance_m), pose
    length_m = 0.0
    for a, b in pairwise(result.path):
        step_m = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
        turn_rad = abs(wrap_angle(b.heading_rad - a.heading_rad))
        assert step_m <= config.interpolation_step_m * (1 + 1e-9)
        assert turn_rad * REACH_M <= config.interpolation_step_m * (1 + 1e-9)
        length_m += step_m
    assert result.length_m == pytest.approx(length_m, rel=1e-12, abs=1e-12)


def test_open_floor_path_is_the_straight_segment(open_floor):
    start, goal = BasePose(1.0, 1.2, 0.3), BasePose(4.7, 5.1, -2.0)
    result = plan_base_path(open_floor, FOOTPRINT, start, goal, CONFIG)
    assert result.status is PlanStatus.EXACT
    assert_valid_path(result, open_floor, start, goal)
    straight_m = math.hypot(goal.x_m - start.x_m, goal.y_m - start.y_m)
    assert result.length_m == pytest.approx(straight_m, rel=1e-9)


def test_heading_wraps_and_turns_the_short_way(open_floor):
    start, goal = BasePose(2.0, 2.0, 3.0 + 2 * math.pi), BasePose(3.0, 2.0, -3.0)
    result = plan_base_path(open_floor, FOOTPRINT, start, goal, CONFIG)
    assert result.status is PlanStatus.EXACT
    assert_valid_path(result, open_floor, start, goal)
    # Through +-pi, not through 0.
    assert all(abs(p.heading_rad) >= 3.0 - 1e-9 for p in result.path)


def test_path_through_the_gap_in_a_wall(wall_with_gap):
    start, goal = BasePose(1.0, 1.0, 0.0), BasePose(5.0, 5.0, math.pi / 2)
    result = plan_base_path(wall_with_gap, FOOTPRINT, start, goal, CONFIG)
    assert result.status is PlanStatus.EXACT
    assert_valid_path(result, wall_with_gap, start, goal)
    crossing = [p for p in result.path if abs(p.x_m - 3.0) < 0.05]
    assert crossing and all(2.5 < p.y_m < 3.5 for p in crossing)
    assert result.length_m > math.hypot(4.0, 4.0)


def test_many_random_queries_in_clutter(clutter, clutter_planner):
    rng = np.random.default_rng(11)
    margin_m = acceptance_margin_m(clutter_planner, clutter)
    times_s, searched = [], 0
    for _ in range(30):
        start = sample_free_pose(clutter, rng, margin_m)
        goal = sample_free_pose(clutter, rng, margin_m)
        result = clutter_planner.plan(start, goal)
        assert result.status is PlanStatus.EXACT, result.reason
        assert_valid_path(result, clutter, start, goal)
        times_s.append(result.planning_time_s)
        searched += result.reason == "RRTConnect path"
    assert searched >= 10  # the map blocks enough straight segments to exercise the search
    assert float(np.median(times_s)) < 0.25  # loose: CI machines are slow; the target is 50 ms


def test_fast_check_is_conservative_and_not_much_more(clutter, clutter_planner):
    rng = np.random.default_rng(3)
    margin_m = acceptance_margin_m(clutter_planner, clutter)
    accepted = 0
    for _ in range(400):
        pose = BasePose(*rng.uniform([0.0, 0.0, -math.pi], [6.0, 6.0, math.pi]))
        if clutter_planner.is_valid(pose):
            accepted += 1
            assert not clutter.footprint_collides(pose, FOOTPRINT, CONFIG.clearance_m), pose
        else:
            assert clutter.footprint_collides(pose, FOOTPRINT, margin_m), pose
    assert accepted > 50


def test_walled_off_goal_fails_cleanly_within_the_budget():
    # The goal corner [3.3, 6] x [3.3, 6] is closed off by two walls and the map edge.
    occupancy = OccupancyMap.from_boxes(
        BOUNDS_M, [(4.6, 3.2, 1.5, 0.1, 0.0), (3.2, 4.6, 0.1, 1.5, 0.0)]
    )
    config = OmplPlannerSettings(time_budget_s=0.3)
    start, goal = BasePose(1.0, 1.0, 0.0), BasePose(4.8, 4.8, 1.0)
    result = plan_base_path(occupancy, FOOTPRINT, start, goal, config)
    assert result.status is not PlanStatus.EXACT
    assert "goal not reached" in result.reason
    assert result.planning_time_s < config.time_budget_s + 0.5
    if result.status is PlanStatus.APPROXIMATE:
        assert_valid_path(result, occupancy, start, goal, config)


def test_goal_and_start_in_collision_are_reported(wall_with_gap):
    free, blocked = BasePose(1.0, 1.0, 0.0), BasePose(3.0, 1.0, 0.5)
    for start, goal, reason in (
        (free, blocked, "goal in collision"),
        (blocked, free, "start in collision"),
    ):
        result = plan_base_path(wall_with_gap, FOOTPRINT, start, goal, CONFIG)
        assert result.status is PlanStatus.FAILED
        assert result.reason == reason
        assert result.path == ()


def test_goal_off_the_map_is_in_collision(open_floor):
    result = plan_base_path(open_floor, FOOTPRINT, BasePose(1, 1, 0), BasePose(5.9, 3, 0), CONFIG)
    assert result.status is PlanStatus.FAILED
    assert result.reason == "goal in collision"


def test_goal_just_outside_the_clearance_is_flagged_as_within_the_margin(wall_with_gap):
    # Front edge 1 cm beyond the clearance from the rasterised wall face: free on the exact check.
    row, _ = wall_with_gap.world_to_cell(np.array([[0.0, 1.0]]))[0]
    face_x_m = wall_with_gap.cell_centre_world(row, int(np.argmax(wall_with_gap.grid[row])))[0]
    face_x_m -= wall_with_gap.resolution_m / 2
    goal = BasePose(face_x_m - FOOTPRINT.x_max_m - CONFIG.clearance_m - 0.01, 1.0, 0.0)
    assert not wall_with_gap.footprint_collides(goal, FOOTPRINT, CONFIG.clearance_m)
    result = plan_base_path(wall_with_gap, FOOTPRINT, BasePose(1.0, 1.0, 0.0), goal, CONFIG)
    assert result.status is PlanStatus.FAILED
    assert result.reason.startswith("goal is free but within the planner's safety margin")


def test_same_seed_gives_the_same_path(wall_with_gap):
    start, goal = BasePose(1.0, 1.0, 0.0), BasePose(5.0, 5.0, 2.0)
    config = OmplPlannerSettings()
    first = make_planner(config, wall_with_gap, FOOTPRINT, seed=5).plan(start, goal)
    again = make_planner(config, wall_with_gap, FOOTPRINT, seed=5).plan(start, goal)
    reused = make_planner(config, wall_with_gap, FOOTPRINT, seed=5)
    reused.plan(BasePose(1.0, 5.0, 0.0), BasePose(5.0, 1.0, 0.0))
    assert first.reason == "RRTConnect path"
    assert first.path == again.path == reused.plan(start, goal).path


def test_unknown_planner_type_lists_the_valid_names(open_floor):
    with pytest.raises(ValueError, match="ompl_rrtconnect") as error:
        make_planner(PlannerSettings(type="a_star"), open_floor, FOOTPRINT)
    assert "a_star" in str(error.value)
    assert "ompl_rrtconnect" in PLANNERS


def test_config_rejects_nonsense(open_floor):
    with pytest.raises(ValueError, match="time_budget_s"):
        OmplPlannerSettings(time_budget_s=0.0)
    with pytest.raises(ValueError, match="interpolation_step_m"):
        OmplPlannerSettings(interpolation_step_m=-0.1)
    with pytest.raises(ValueError, match="seed"):
        make_planner(OmplPlannerSettings(), open_floor, FOOTPRINT, seed=-1)
