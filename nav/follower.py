"""Drive the simulated PandaOmron base along a planned path, or teleport it to the path's end.

A follower takes a dense path of base poses (as :mod:`nav.planner` returns) and brings the robot
to its last pose, reporting how well and how fast it got there and what it touched on the way.
Two followers are registered:

* ``pose_tracking`` closes the loop on the simulated base pose at the control rate. It follows a
  carrot a fixed lookahead ahead of the robot's progress along the path, so translation and
  heading change together as the planner interpolated them, and near the end the same law
  becomes a proportional pose stabiliser on the goal. Speeds, accelerations and the deceleration
  into the goal are limited. The gripper action is zero (robosuite leaves the grip as it is) and
  the arm is held where it was in the base frame: the env's OSC takes deltas from the achieved
  pose, so a zero delta lets the arm sag and drift under the base's accelerations (about 0.3 m
  forward over a 2.5 m drive); each step's delta instead points back at the start pose.
* ``teleport`` sets the base pose exactly, for studies that only care where the base ends up.

Path progress is measured in "seconds at full speed": a step of ``d`` metres and ``a`` radians
costs ``max(d / max_speed_mps, a / max_yaw_rate_radps)``, which weighs translation against
rotation by what the base can actually do.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from itertools import pairwise
from typing import Protocol

import mujoco
import numpy as np

from nav.settings import (
    FOLLOWER_SETTINGS,
    FollowerSettings,
    PoseTrackingFollowerSettings,
    TeleportFollowerSettings,
)
from ovmm.world.env import ACTION_DIM, ARM_ACTION_DIM, OvmmKitchen
from ovmm.world.geometry import BasePose, wrap_angle, wrap_angles

# The robot counts as at rest once a control step moves it less than this.
_REST_STEP_M = 1e-4
_REST_STEP_RAD = 1e-3
# Near the goal the base is stopped once it is within this share of the tolerance, so that the
# small drift while it comes to rest does not take it back outside the tolerance.
_STOP_BAND = 0.25
# Progress is searched for this far (seconds at full speed) beyond the lookahead, which bounds
# how far ahead a loop in the path can make the follower skip.
_PROGRESS_WINDOW_S = 0.5
# The path is resampled so that consecutive poses are at most this far apart (seconds at full
# speed): 1 cm and about 1 degree at the default limits.
_RESAMPLE_S = 0.02
# The arm's OSC takes deltas scaled to [-1, 1] by these (robosuite's default_pandaomron.json).
_OSC_MAX_DELTA_M = 0.05
_OSC_MAX_DELTA_RAD = 0.5
_GRIP_SITE = "gripper0_right_grip_site"


class FollowStatus(StrEnum):
    """Outcome of following a path."""

    REACHED = "reached"
    TIMEOUT = "timeout"
    COLLISION = "collision"


@dataclass(frozen=True)
class FollowResult:
    """What following one path did.

    Attributes:
        status: ``REACHED`` when the base came to rest within tolerance of the path's end.
        mode: The follower type that produced this result (``pose_tracking`` or ``teleport``).
        goal: The path's last pose.
        reached_pose: Base pose when following ended.
        position_error_m: Distance from ``reached_pose`` to ``goal``.
        heading_error_rad: Absolute heading difference from ``reached_pose`` to ``goal``.
        sim_time_s: Simulated time spent driving.
        steps: Control steps taken.
        path_length_m: Distance the base pivot actually travelled (0 for a teleport).
        contacts: Unique (robot geom, kitchen geom) pairs that touched, sorted; for a teleport,
            those touching at the landing pose.
        contact_steps: Control steps that ended with at least one robot-kitchen contact.
        grip_drift_m: How far the grip site ended from where it started, in the base frame.
    """

    status: FollowStatus
    mode: str
    goal: BasePose
    reached_pose: BasePose
    position_error_m: float
    heading_error_rad: float
    sim_time_s: float
    steps: int
    path_length_m: float
    contacts: tuple[tuple[str, str], ...]
    contact_steps: int
    grip_drift_m: float


class BaseFollower(Protocol):
    """What :func:`make_follower` returns."""

    def follow(self, env: OvmmKitchen, path: Sequence[BasePose]) -> FollowResult:
        """Bring the base from its current pose to ``path[-1]`` along ``path``."""
        ...


#: Follower classes by their settings' ``type``; constructed as ``cls(settings)``.
FOLLOWERS: dict[str, type] = {}


def register_follower(name: str, settings: type[FollowerSettings] | None = None) -> Callable[[type], type]:
    """Class decorator that makes a follower available to :func:`make_follower` as ``name``.

    ``settings`` (a :class:`~nav.settings.FollowerSettings` subclass) is what a scenario's
    ``follower: {type: name, ...}`` loads; without one the follower has nothing to set.
    """

    def register(cls: type) -> type:
        if name in FOLLOWERS:
            raise ValueError(f"follower type {name!r} is already registered")
        FOLLOWER_SETTINGS.register_component(name, cls, settings)
        FOLLOWERS[name] = cls
        return cls

    return register


def make_follower(config: FollowerSettings) -> BaseFollower:
    """Build the follower named by ``config.type``.

    Raises:
        ValueError: ``config.type`` is not registered; the message lists the valid names.
    """
    try:
        cls = FOLLOWERS[config.type]
    except KeyError:
        valid = ", ".join(sorted(FOLLOWERS))
        raise ValueError(f"unknown follower type {config.type!r}; valid types: {valid}") from None
    return cls(config)


@register_follower("teleport", settings=TeleportFollowerSettings)
class TeleportFollower:
    """Set the base exactly to the path's last pose; no simulated time passes."""

    def __init__(self, config: TeleportFollowerSettings | None = None):
        self.config = config or TeleportFollowerSettings()

    def follow(self, env: OvmmKitchen, path: Sequence[BasePose]) -> FollowResult:
        """Teleport to ``path[-1]`` and report the contacts at the landing pose.

        Raises:
            ValueError: ``path`` is empty.
        """
        goal = _goal(path)
        arm = _ArmHold(env)
        env.set_base_pose(goal)
        contacts = tuple(sorted(set(env.robot_kitchen_contacts())))
        return _result(FollowStatus.REACHED, self.config.type, goal, env.base_pose(), 0, 0.0,
                       0.0, contacts, 0, arm.drift_m(env))


@register_follower("pose_tracking", settings=PoseTrackingFollowerSettings)
class PoseTrackingFollower:
    """Closed-loop carrot following with a final pose-stabilising phase, on a holonomic base."""

    def __init__(self, config: PoseTrackingFollowerSettings | None = None):
        self.config = config or PoseTrackingFollowerSettings()

    def follow(self, env: OvmmKitchen, path: Sequence[BasePose]) -> FollowResult:
        """Drive from the current base pose along ``path`` until at rest at its end, or timeout.

        The robot need not start exactly on ``path[0]``: it joins the path where it is closest.

        Raises:
            ValueError: ``path`` is empty.
        """
        cfg = self.config
        goal = _goal(path)
        track = _Track(path, cfg.max_speed_mps, cfg.max_yaw_rate_radps)
        dt_s = float(env.control_timestep)
        max_steps = math.floor(cfg.timeout_s / dt_s + 1e-9)
        lookahead_s = cfg.lookahead_m / cfg.max_speed_mps
        # Deceleration into the goal in units of full speed per second: the tighter of the two.
        decel_per_s = min(cfg.max_accel_mps2 / cfg.max_speed_mps,
                          cfg.max_yaw_accel_radps2 / cfg.max_yaw_rate_radps)
        action = np.zeros(ACTION_DIM)  # the gripper action stays zero: keep the grip
        arm = _ArmHold(env)
        cmd = np.zeros(3)  # world-frame (vx m/s, vy m/s, yaw rate rad/s) of the last step
        pose = env.base_pose()
        progress, driven_m, steps, contact_steps = 0, 0.0, 0, 0
        contacts: set[tuple[str, str]] = set()
        at_rest = True
        status = FollowStatus.TIMEOUT
        while True:
            pos_err_m, head_err_rad = pose.distance_to(goal)
            if not cmd.any() and at_rest and pos_err_m <= cfg.tolerance_m \
                    and head_err_rad <= cfg.tolerance_rad:
                status = FollowStatus.REACHED
                break
            if steps >= max_steps:
                break
            progress = track.progress(pose, progress, lookahead_s)
            carrot, remaining_s = track.carrot(pose, progress, lookahead_s)
            if (carrot == goal and pos_err_m <= _STOP_BAND * cfg.tolerance_m
                    and head_err_rad <= _STOP_BAND * cfg.tolerance_rad):
                wanted = np.zeros(3)
            else:
                wanted = self._velocity_to(pose, carrot, remaining_s, decel_per_s)
            cmd = self._accel_limited(cmd, wanted, dt_s)
            c, s = math.cos(pose.heading_rad), math.sin(pose.heading_rad)
            action[ARM_ACTION_DIM + 1:] = (c * cmd[0] + s * cmd[1], -s * cmd[0] + c * cmd[1],
                                           cmd[2])
            action[:ARM_ACTION_DIM] = arm.action(env)
            env.step(action)
            steps += 1
            previous, pose = pose, env.base_pose()
            step_m, step_rad = pose.distance_to(previous)
            driven_m += step_m
            at_rest = step_m < _REST_STEP_M and step_rad < _REST_STEP_RAD
            touching = env.robot_kitchen_contacts()
            if touching:
                contacts.update(touching)
                contact_steps += 1
                if cfg.stop_on_contact:
                    status = FollowStatus.COLLISION
                    break
        return _result(status, cfg.type, goal, pose, steps, steps * dt_s, driven_m,
                       tuple(sorted(contacts)), contact_steps, arm.drift_m(env))

    def _velocity_to(self, pose: BasePose, carrot: BasePose, remaining_s: float,
                     decel_per_s: float) -> np.ndarray:
        """World-frame velocity towards ``carrot``, slowed so the base can stop at the goal."""
        cfg = self.config
        error = np.array([carrot.x_m - pose.x_m, carrot.y_m - pose.y_m,
                          wrap_angle(carrot.heading_rad - pose.heading_rad)])
        to_carrot_s = _cost_s(error, cfg.max_speed_mps, cfg.max_yaw_rate_radps)
        if to_carrot_s == 0.0:
            return np.zeros(3)
        # Share of full speed: capped by full speed, by the braking distance and, close to the
        # goal, by the proportional gain (which then makes the velocity gain * error).
        share = min(1.0, math.sqrt(2.0 * decel_per_s * remaining_s), cfg.gain_per_s * remaining_s)
        # error / to_carrot_s moves at full speed in the limiting component and keeps the two
        # components in the proportion the path asks for.
        return error / to_carrot_s * share

    def _accel_limited(self, cmd: np.ndarray, wanted: np.ndarray, dt_s: float) -> np.ndarray:
        cfg = self.config
        dv = wanted[:2] - cmd[:2]
        dv_mps = float(np.hypot(*dv))
        max_dv_mps = cfg.max_accel_mps2 * dt_s
        if dv_mps > max_dv_mps:
            dv *= max_dv_mps / dv_mps
        max_dw_radps = cfg.max_yaw_accel_radps2 * dt_s
        dw = float(np.clip(wanted[2] - cmd[2], -max_dw_radps, max_dw_radps))
        return np.array([cmd[0] + dv[0], cmd[1] + dv[1], cmd[2] + dw])


class _Track:
    """A path resampled finely and parametrised by cumulative cost in seconds at full speed."""

    def __init__(self, path: Sequence[BasePose], max_speed_mps: float, max_yaw_rate_radps: float):
        self._v, self._w = max_speed_mps, max_yaw_rate_radps
        # Resampling lets progress move smoothly along a sparse path (e.g. start and goal only).
        poses = [path[0]]
        for a, b in pairwise(path):
            delta = _delta(a, b)
            n = math.ceil(_cost_s(delta, self._v, self._w) / _RESAMPLE_S)
            poses.extend(BasePose(a.x_m + i / n * delta[0], a.y_m + i / n * delta[1],
                                  wrap_angle(a.heading_rad + i / n * delta[2]))
                         for i in range(1, n))
            if n:
                poses.append(b)
        self.poses = tuple(poses)
        self.xyh = np.array([p.as_array() for p in self.poses])
        steps = [_cost_s(_delta(a, b), self._v, self._w) for a, b in pairwise(self.poses)]
        self.cost_s = np.concatenate([[0.0], np.cumsum(steps)])

    def progress(self, pose: BasePose, index: int, lookahead_s: float) -> int:
        """Index of the path pose closest to ``pose``, searched forward from ``index``."""
        end = int(np.searchsorted(self.cost_s, self.cost_s[index] + lookahead_s + _PROGRESS_WINDOW_S,
                                  side="right"))
        window = self.xyh[index:end]
        dxy = np.hypot(window[:, 0] - pose.x_m, window[:, 1] - pose.y_m)
        dh = np.abs(wrap_angles(window[:, 2] - pose.heading_rad))
        cost = np.maximum(dxy / self._v, dh / self._w)
        return index + int(np.argmin(cost))

    def carrot(self, pose: BasePose, index: int, lookahead_s: float) -> tuple[BasePose, float]:
        """The first path pose at least ``lookahead_s`` beyond pose ``index`` (or the goal).

        Returns:
            The carrot and the cost from ``pose`` to the goal through it.
        """
        target_s = self.cost_s[index] + lookahead_s
        i = min(int(np.searchsorted(self.cost_s, target_s)), len(self.poses) - 1)
        carrot = self.poses[i]
        beyond_s = float(self.cost_s[-1] - self.cost_s[i])
        return carrot, beyond_s + _cost_s(_delta(pose, carrot), self._v, self._w)


class _ArmHold:
    """Keeps the grip site where it was when built, in the base frame, with OSC deltas."""

    def __init__(self, env: OvmmKitchen):
        self._site = env.mj_model.site(_GRIP_SITE).id
        self._pos_m, self._rot = self._grip_in_base(env)

    def _grip_in_base(self, env: OvmmKitchen) -> tuple[np.ndarray, np.ndarray]:
        """Grip site position and orientation in the (yaw-only) base frame."""
        pose = env.base_pose()
        c, s = math.cos(pose.heading_rad), math.sin(pose.heading_rad)
        world_base = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        d = env.mj_data
        pos_m = world_base.T @ (d.site_xpos[self._site] - [pose.x_m, pose.y_m, 0.0])
        return pos_m, world_base.T @ d.site_xmat[self._site].reshape(3, 3)

    def action(self, env: OvmmKitchen) -> np.ndarray:
        """The OSC delta (base frame, scaled to [-1, 1]) that sets the goal back to the start."""
        pos_m, rot = self._grip_in_base(env)
        # The OSC's orientation goal is delta_rotation @ current, so the delta is start @ current^T.
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, (self._rot @ rot.T).ravel())
        rotvec_rad = np.empty(3)
        mujoco.mju_quat2Vel(rotvec_rad, quat, 1.0)
        delta = np.concatenate([(self._pos_m - pos_m) / _OSC_MAX_DELTA_M,
                                rotvec_rad / _OSC_MAX_DELTA_RAD])
        return np.clip(delta, -1.0, 1.0)

    def drift_m(self, env: OvmmKitchen) -> float:
        """Distance of the grip site from its start, in the base frame."""
        return float(np.linalg.norm(self._grip_in_base(env)[0] - self._pos_m))


def _delta(a: BasePose, b: BasePose) -> np.ndarray:
    return np.array([b.x_m - a.x_m, b.y_m - a.y_m, wrap_angle(b.heading_rad - a.heading_rad)])


def _cost_s(delta: np.ndarray, max_speed_mps: float, max_yaw_rate_radps: float) -> float:
    """Time a pose change takes at full speed, translation and rotation done together."""
    return max(math.hypot(delta[0], delta[1]) / max_speed_mps, abs(delta[2]) / max_yaw_rate_radps)


def _goal(path: Sequence[BasePose]) -> BasePose:
    if len(path) == 0:
        raise ValueError("cannot follow an empty path")
    return path[-1]


def _result(status: FollowStatus, mode: str, goal: BasePose, pose: BasePose, steps: int,
            sim_time_s: float, driven_m: float, contacts: tuple[tuple[str, str], ...],
            contact_steps: int, grip_drift_m: float) -> FollowResult:
    pos_err_m, head_err_rad = pose.distance_to(goal)
    return FollowResult(status=status, mode=mode, goal=goal, reached_pose=pose,
                        position_error_m=pos_err_m, heading_error_rad=head_err_rad,
                        sim_time_s=sim_time_s, steps=steps, path_length_m=driven_m,
                        contacts=contacts, contact_steps=contact_steps,
                        grip_drift_m=grip_drift_m)
