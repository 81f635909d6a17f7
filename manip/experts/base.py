"""Scripted-expert machinery: fixture frames, waypoint phases and the OSC tracking law.

An expert is a list of :class:`Phase` objects, each a goal pose of the gripper's grip site in the
target fixture's frame (the module frame of ``ovmm.world.kitchen``: x to the viewer's right, y
into the counter, z up, origin on the floor at the module's front-face centre), a gripper command
and an end condition. :class:`Expert.act` turns the current phase's goal into a 10-dim env action:
a clipped proportional step of the arm's OSC_POSE delta (robosuite interprets both the position and
the axis-angle delta in the robot base frame, relative to the achieved pose), the gripper command,
and a zero base velocity.

Experts are privileged: goals are recomputed every step from the simulator's fixture sites and
joint positions (``env.site_xpos``, ``env.joint_qpos``), so they are closed-loop in the fixture
state, but they are not a policy a real robot could run.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from ovmm.world.env import ACTION_DIM, ARM_ACTION_DIM
from ovmm.world.kitchen import FixtureSpec

GRIP_SITE = "gripper0_right_grip_site"
GRIPPER_OPEN = -1.0
GRIPPER_CLOSED = 1.0
#: OSC_POSE input scaling (robosuite's default PandaOmron config): input 1 = 0.05 m / 0.5 rad.
OSC_POS_SCALE_M = 0.05
OSC_ROT_SCALE_RAD = 0.5
#: Share of the remaining position / orientation error commanded per control step.
POS_GAIN = 1.0
ROT_GAIN = 1.0
#: Integral gain on the position error: the OSC's null-space pull towards the home posture leaves
#: a steady offset of a few centimetres near the edges of the workspace.
POS_I_GAIN = 0.3
MAX_INTEGRAL_M = 0.06
INTEGRAL_ZONE_M = 0.02
MAX_STEP_M = 0.05  # the full OSC input: the arm covers only part of each step
MAX_ROT_STEP_RAD = 0.4

# Grip-site orientations in the fixture frame (columns: site x = finger-separation axis, site y,
# site z = approach axis). "Down" matches the arm's home pose: fingers separate along the
# fixture's x, pointing at the floor; "forward" points into the counter, fingers still along x.
R_DOWN_FIX = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]).T
R_FORWARD_FIX = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]).T

Goal = tuple[np.ndarray, np.ndarray]  # (grip-site position, orientation), fixture frame


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation about z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def down_with_fingers_along(axis_fix: np.ndarray) -> np.ndarray:
    """Pointing-down orientation whose finger-separation axis lies along a horizontal direction."""
    x = np.array([axis_fix[0], axis_fix[1], 0.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def pitched_down(pitch_rad: float) -> np.ndarray:
    """Pointing-down orientation tilted ``pitch_rad`` towards the counter (fingers along x)."""
    z = np.array([0.0, np.sin(pitch_rad), -np.cos(pitch_rad)])
    x = np.array([-1.0, 0.0, 0.0])
    return np.column_stack([x, np.cross(z, x), z])


def rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).ravel())
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


@dataclass(frozen=True)
class FixtureFrame:
    """A fixture's module frame in the world: origin and rotation (columns = module axes)."""

    origin_w: np.ndarray
    R_w: np.ndarray

    @classmethod
    def of(cls, fixture: FixtureSpec) -> FixtureFrame:
        """Frame of the fixture's module (front-face centre on the floor, x right, y inward)."""
        x, y = fixture.front_xy_m
        # The viewer's right is the facing heading minus 90 degrees.
        return cls(np.array([x, y, 0.0]), rot_z(fixture.facing_heading_rad - np.pi / 2))

    def point_w(self, p_fix: np.ndarray) -> np.ndarray:
        """Fixture-frame point to world."""
        return self.origin_w + self.R_w @ p_fix

    def point_fix(self, p_w: np.ndarray) -> np.ndarray:
        """World point to the fixture frame."""
        return self.R_w.T @ (p_w - self.origin_w)


def base_rotation_w(env) -> np.ndarray:
    """Rotation of the robot base frame (yaw only) in the world."""
    return rot_z(env.base_pose().heading_rad)


def grip_rotation_w(env) -> np.ndarray:
    """World orientation of the grip site (the OSC's controlled frame)."""
    return env.mj_data.site_xmat[env.mj_model.site(GRIP_SITE).id].reshape(3, 3).copy()


@dataclass
class Phase:
    """One waypoint of a scripted expert.

    Attributes:
        name: phase name (exposed as :attr:`Expert.phase`).
        goal: ``env -> (pos_fix, R_fix)`` grip-site goal in the fixture frame, re-evaluated every
            step (so a goal may follow a moving handle or a turning knob).
        gripper: gripper command (-1 open, +1 closed).
        until: ``env -> bool`` ending the phase; ``None`` ends it once the goal is reached within
            ``tol_m`` and ``tol_rad``.
        max_steps: the phase ends after this many steps whatever ``until`` says.
        min_steps: the phase lasts at least this many steps (e.g. to let the gripper close).
        tol_m: position tolerance for "reached".
        tol_rad: orientation tolerance for "reached".
        max_step_m: largest commanded position step (sets the phase's speed).
        firm_axis: a unit direction in the fixture frame to push along with the full
            ``max_step_m`` while the goal lies ahead on it, however near (a push against a part
            that resists: the stove knob's friction); across it the step is proportional, and the
            phase has no integral term. The step is then a function of what the policy observes;
            a wound-up integral is not.
    """

    name: str
    goal: Callable[[object], Goal]
    gripper: float = GRIPPER_CLOSED
    until: Callable[[object], bool] | None = None
    max_steps: int = 60
    min_steps: int = 0
    tol_m: float = 0.01
    tol_rad: float = 0.1
    max_step_m: float = MAX_STEP_M
    firm_axis: tuple[float, float, float] | None = None


class Expert(ABC):
    """Closed-loop scripted policy: :meth:`reset` plans phases, :meth:`act` tracks them.

    Subclasses implement :meth:`_plan`. After the last phase :attr:`done` is true and :meth:`act`
    holds the arm still.
    """

    name = "expert"
    #: Integral gain on the position error near a goal. An integral is state the policy cannot
    #: observe: an expert whose phases all end on what the policy sees sets it to 0.
    pos_i_gain = POS_I_GAIN

    def __init__(self) -> None:
        self._phases: list[Phase] = []
        self._k = 0
        self._steps_in_phase = 0
        self._integral_base = np.zeros(3)
        self.frame: FixtureFrame | None = None
        self.fixture: FixtureSpec | None = None

    def reset(self, env, task, instance) -> None:
        """Plan the phases for this episode (call after the env reset and base placement)."""
        self.fixture = task.target_fixture(instance)
        self.frame = FixtureFrame.of(self.fixture)
        self._phases = self._plan(env, task, instance)
        self._k = 0
        self._steps_in_phase = 0
        self._integral_base = np.zeros(3)

    @abstractmethod
    def _plan(self, env, task, instance) -> list[Phase]:
        """The phases (waypoints in the fixture's frame) of this episode."""

    @property
    def done(self) -> bool:
        """Whether every phase has finished."""
        return self._k >= len(self._phases)

    @property
    def phase(self) -> str:
        """Name of the current phase (``"done"`` at the end)."""
        return "done" if self.done else self._phases[self._k].name

    # -- helpers for subclasses -------------------------------------------------------------
    def site_fix(self, env, site: str) -> np.ndarray:
        """A site's position in the fixture frame."""
        return self.frame.point_fix(env.site_xpos(site))

    def grip_fix(self, env) -> np.ndarray:
        """The grip site's position in the fixture frame."""
        return self.frame.point_fix(env.eef_pos())

    # -- control ----------------------------------------------------------------------------
    def _errors(self, env, phase: Phase) -> tuple[np.ndarray, np.ndarray]:
        """Position and orientation errors, both in the base frame."""
        p_fix, R_fix = phase.goal(env)
        R_b = base_rotation_w(env)
        pos_err_base = R_b.T @ (self.frame.point_w(p_fix) - env.eef_pos())
        R_goal_w = self.frame.R_w @ R_fix
        rot_err_base = R_b.T @ rotvec(R_goal_w @ grip_rotation_w(env).T)
        return pos_err_base, rot_err_base

    def _phase_over(self, env, phase: Phase) -> bool:
        if self._steps_in_phase >= phase.max_steps:
            return True
        if self._steps_in_phase < phase.min_steps:
            return False
        if phase.until is not None:
            return bool(phase.until(env))
        pos_err, rot_err = self._errors(env, phase)
        return np.linalg.norm(pos_err) <= phase.tol_m and np.linalg.norm(rot_err) <= phase.tol_rad

    def act(self, env) -> np.ndarray:
        """Next 10-dim action: OSC delta toward the current phase's goal, gripper, zero base."""
        while not self.done and self._phase_over(env, self._phases[self._k]):
            self._k += 1
            self._steps_in_phase = 0
            self._integral_base = np.zeros(3)
        action = np.zeros(ACTION_DIM)
        if self.done:
            action[ARM_ACTION_DIM] = self._phases[-1].gripper if self._phases else GRIPPER_OPEN
            return action
        phase = self._phases[self._k]
        pos_err, rot_err = self._errors(env, phase)
        if phase.firm_axis is not None:
            axis = base_rotation_w(env).T @ self.frame.R_w @ np.asarray(phase.firm_axis, dtype=float)
            along = float(pos_err @ axis)
            across = POS_GAIN * (pos_err - along * axis)
            norm = np.linalg.norm(across)
            if norm > phase.max_step_m:
                across *= phase.max_step_m / norm
            step_m = across + (phase.max_step_m if along > 0 else POS_GAIN * along) * axis
        else:
            step_m = POS_GAIN * pos_err
            if self.pos_i_gain > 0:
                if np.linalg.norm(pos_err) < INTEGRAL_ZONE_M:  # only near the goal: no overshoot on moves
                    self._integral_base += pos_err
                norm = np.linalg.norm(self._integral_base)
                if norm > MAX_INTEGRAL_M / self.pos_i_gain:
                    self._integral_base *= MAX_INTEGRAL_M / self.pos_i_gain / norm
                step_m = step_m + self.pos_i_gain * self._integral_base
            norm = np.linalg.norm(step_m)
            if norm > phase.max_step_m:
                step_m *= phase.max_step_m / norm
        step_rad = ROT_GAIN * rot_err
        norm = np.linalg.norm(step_rad)
        if norm > MAX_ROT_STEP_RAD:
            step_rad *= MAX_ROT_STEP_RAD / norm
        action[:3] = step_m / OSC_POS_SCALE_M
        action[3:6] = step_rad / OSC_ROT_SCALE_RAD
        action[ARM_ACTION_DIM] = phase.gripper
        self._steps_in_phase += 1
        return action
