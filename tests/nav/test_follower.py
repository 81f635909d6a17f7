"""Base path follower tests, driving the simulated PandaOmron in layout 0 (a galley kitchen)."""

import math

import numpy as np
import pytest

from nav.follower import FOLLOWERS, FollowStatus, make_follower
from nav.planner import PlanStatus, make_planner
from nav.settings import (
    FollowerSettings,
    OmplPlannerSettings,
    PoseTrackingFollowerSettings,
    TeleportFollowerSettings,
)
from ovmm.world.env import ARM_ACTION_DIM, ROBOT_FOOTPRINT, make_env
from ovmm.world.geometry import BasePose, wrap_angle
from ovmm.world.tasks import get_task

CONFIG = PoseTrackingFollowerSettings()
# In the corridor between the two counter runs, clear of both.
OPEN_START = BasePose(1.2, 2.2, 0.0)
OPEN_GOAL = BasePose(3.7, 2.2, 0.0)
# Backed into the alcove west of the south run: the way to the north drawers leads out of it and
# around the run's end, so the planner has to search and the path turns.
ALCOVE_START = BasePose(0.42, 0.55, math.pi / 2)


@pytest.fixture(scope="module")
def env():
    env = make_env(0, 0)
    yield env
    env.close()


@pytest.fixture
def fresh(env):
    env.reset()
    return env


@pytest.fixture(scope="module")
def planner(env):
    return make_planner(OmplPlannerSettings(), env.kitchen.occupancy, ROBOT_FOOTPRINT)


class Recorder:
    """Passes everything through to the env and records each step's action and start pose."""

    def __init__(self, env):
        self._env = env
        self.actions, self.poses = [], []

    def step(self, action):
        self.actions.append(np.array(action))
        self.poses.append(self._env.base_pose())
        self._env.step(action)

    def __getattr__(self, name):
        return getattr(self._env, name)


def follow_from(env, start, path, config=CONFIG):
    env.set_base_pose(start)
    return make_follower(config).follow(env, path)


def assert_reached(result, config=CONFIG):
    assert result.status is FollowStatus.REACHED, result
    assert result.position_error_m <= config.tolerance_m
    assert result.heading_error_rad <= config.tolerance_rad
    assert result.contacts == () and result.contact_steps == 0


def test_straight_path_on_open_floor(fresh, planner):
    plan = planner.plan(OPEN_START, OPEN_GOAL)
    assert plan.reason == "straight segment is free"
    result = follow_from(fresh, OPEN_START, plan.path)
    assert_reached(result)
    assert result.mode == "pose_tracking"
    assert result.reached_pose == fresh.base_pose()
    assert result.steps > 0 and result.sim_time_s == pytest.approx(result.steps * fresh.control_timestep)
    assert result.path_length_m == pytest.approx(plan.length_m, rel=0.02)
    # At most 0.5 m/s, plus the time to speed up and settle.
    assert plan.length_m / CONFIG.max_speed_mps < result.sim_time_s < plan.length_m / 0.5 + 2.0
    assert result.grip_drift_m < 0.01


def test_path_around_a_counter_reaches_the_drawer_without_contact(fresh, planner):
    task = get_task("close_drawer", fresh.kitchen)
    goal = task.oracle_pose(fresh.kitchen.fixture("drawer_r0m3_top"))
    plan = planner.plan(ALCOVE_START, goal)
    assert plan.status is PlanStatus.EXACT and plan.reason == "RRTConnect path"
    # The path bends around the counter's end, well off the (blocked) straight segment.
    dx_m, dy_m = goal.x_m - ALCOVE_START.x_m, goal.y_m - ALCOVE_START.y_m
    offsets_m = [abs((p.x_m - ALCOVE_START.x_m) * dy_m - (p.y_m - ALCOVE_START.y_m) * dx_m)
                 / math.hypot(dx_m, dy_m) for p in plan.path]
    assert max(offsets_m) > 0.1
    env = Recorder(fresh)
    result = follow_from(env, ALCOVE_START, plan.path)
    assert_reached(result)
    assert result.position_error_m <= 0.02 and result.heading_error_rad <= math.radians(2.0)
    assert result.grip_drift_m < 0.01

    # Commands respect the speed and acceleration limits (linear ones in the world frame).
    base = np.array([a[ARM_ACTION_DIM + 1:] for a in env.actions])
    headings = np.array([p.heading_rad for p in env.poses])
    c, s = np.cos(headings), np.sin(headings)
    world = np.stack([c * base[:, 0] - s * base[:, 1], s * base[:, 0] + c * base[:, 1]], axis=1)
    dt_s = fresh.control_timestep
    slack = 1 + 1e-9
    assert np.all(np.hypot(world[:, 0], world[:, 1]) <= CONFIG.max_speed_mps * slack)
    assert np.all(np.abs(base[:, 2]) <= CONFIG.max_yaw_rate_radps * slack)
    world = np.vstack([np.zeros(2), world])
    yaw = np.concatenate([[0.0], base[:, 2]])
    assert np.all(np.linalg.norm(np.diff(world, axis=0), axis=1) <= CONFIG.max_accel_mps2 * dt_s * slack)
    assert np.all(np.abs(np.diff(yaw)) <= CONFIG.max_yaw_accel_radps2 * dt_s * slack)
    # The gripper action stays zero, which robosuite reads as "keep the grip as it is".
    assert np.all(np.array(env.actions)[:, ARM_ACTION_DIM] == 0.0)


def test_teleport_lands_exactly_and_says_so(fresh):
    goal = BasePose(3.1, 1.9, 2.5)
    result = follow_from(fresh, OPEN_START, [OPEN_START, goal], TeleportFollowerSettings())
    assert result.status is FollowStatus.REACHED
    assert result.mode == "teleport"
    assert result.goal == goal
    assert result.position_error_m < 1e-9 and result.heading_error_rad < 1e-9
    assert result.steps == 0 and result.sim_time_s == 0.0 and result.path_length_m == 0.0
    assert result.contacts == ()


def test_tiny_timeout_is_reported(fresh):
    config = PoseTrackingFollowerSettings(timeout_s=0.5)
    result = follow_from(fresh, OPEN_START, [OPEN_START, OPEN_GOAL], config)
    assert result.status is FollowStatus.TIMEOUT
    assert result.steps == 10 and result.sim_time_s == pytest.approx(0.5)
    assert result.position_error_m > 1.0
    assert 0.0 < result.path_length_m < 0.5 * config.max_speed_mps + 1e-6


def test_stop_on_contact_ends_at_the_first_touch(fresh):
    # Towards the east wall: the arm, ahead of the base, touches it first.
    start, goal = BasePose(3.8, 2.2, 0.0), BasePose(4.6, 2.2, 0.0)
    result = follow_from(fresh, start, [start, goal], PoseTrackingFollowerSettings(stop_on_contact=True))
    assert result.status is FollowStatus.COLLISION
    assert result.contact_steps == 1 and result.contacts
    assert all(kitchen == "wall_east" for _, kitchen in result.contacts)


def test_same_start_and_path_give_the_same_result(fresh):
    path = [OPEN_START, BasePose(2.0, 2.6, wrap_angle(1.2))]
    first = follow_from(fresh, OPEN_START, path)
    fresh.reset()
    again = follow_from(fresh, OPEN_START, path)
    assert_reached(first)
    assert first == again


def test_unknown_follower_type_lists_the_valid_names():
    with pytest.raises(ValueError, match="pose_tracking") as error:
        make_follower(FollowerSettings(type="wheel_odometry"))
    assert "teleport" in str(error.value) and "wheel_odometry" in str(error.value)
    assert {"pose_tracking", "teleport"} <= set(FOLLOWERS)


def test_empty_path_and_nonsense_config_are_rejected(fresh):
    with pytest.raises(ValueError, match="empty path"):
        make_follower(CONFIG).follow(fresh, [])
    with pytest.raises(ValueError, match="max_speed_mps"):
        PoseTrackingFollowerSettings(max_speed_mps=0.0)
    with pytest.raises(ValueError, match="timeout_s"):
        PoseTrackingFollowerSettings(timeout_s=-1.0)
