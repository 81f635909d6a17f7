"""The five scripted experts: drawer, single door, microwave button, faucet lever, stove knob.

Every goal is written in the target fixture's module frame (see :mod:`manip.experts.base`) and
re-read from privileged simulator state each step: site positions (``env.site_xpos``) and joint
positions (``env.joint_qpos``). Offsets are tied to the gripper's collision geometry: the finger
pads reach about 9 mm in front of the grip site and 5 mm below it, and the hand body starts 22 mm
above it (so the hand rides over a door's top edge while the pads push the panel).
"""

from __future__ import annotations

import numpy as np

from manip.experts.base import (
    GRIPPER_CLOSED,
    R_DOWN_FIX,
    R_FORWARD_FIX,
    Expert,
    Phase,
    down_with_fingers_along,
    pitched_down,
)
from ovmm.world.kitchen import DRAWER_LEVELS

PAD_HALF_DEPTH_M = 0.009  # finger pad half-extent along the push direction
HANDLE_BAR_HALF_M = 0.011  # handle bars are 22 mm square
DOOR_TOP_Z_M = 0.86  # top edge of a single cabinet door
LEVER_RADIUS_M = 0.01


class DrawerExpert(Expert):
    """Close a drawer by pushing its handle bar into the cabinet.

    Phases: ``lower`` (over the open drawer, just above its front), ``retract`` (back in front of
    it), ``descend`` (in front of the handle), ``push`` (a goal kept 3 cm past the moving handle
    until the slide is within 6 mm of closed), ``retreat``.
    """

    name = "drawer"
    push_past_m = 0.03
    closed_m = 0.006

    def _plan(self, env, task, instance):
        site = self.fixture.site("handle")
        joint = self.fixture.joint("slide").name
        x, _, z = self.site_fix(env, site)

        def handle_y(e):
            return self.site_fix(e, site)[1]

        def front_of(e, gap_m):
            return handle_y(e) - HANDLE_BAR_HALF_M - PAD_HALF_DEPTH_M - gap_m

        # Just over the drawer front's top edge: the arm cannot fold back close to the base higher up.
        clear_z = DRAWER_LEVELS[self.fixture.level][1] + 0.05
        R = R_DOWN_FIX  # fingers side by side along the bar
        start_y = self.grip_fix(env)[1]
        return [
            # Down first: from the folded home pose the arm cannot pull straight back.
            Phase("lower", lambda e: (np.array([x, start_y, clear_z]), R), GRIPPER_CLOSED,
                  tol_m=0.03, max_steps=40),
            Phase("retract", lambda e: (np.array([x, front_of(e, 0.04), clear_z]), R),
                  GRIPPER_CLOSED, tol_m=0.02, max_steps=60),
            Phase("descend", lambda e: (np.array([x, front_of(e, 0.03), z]), R),
                  GRIPPER_CLOSED, tol_m=0.01, max_steps=50),
            Phase("push", lambda e: (np.array([x, front_of(e, -self.push_past_m), z]), R),
                  GRIPPER_CLOSED, until=lambda e: e.joint_qpos(joint) <= self.closed_m,
                  max_steps=120, max_step_m=0.04),
            Phase("retreat", lambda e: (np.array([x, front_of(e, 0.15), z + 0.05]), R),
                  GRIPPER_CLOSED, tol_m=0.03, max_steps=40),
        ]


class DoorExpert(Expert):
    """Close a single cabinet door by sweeping its outer face shut from above its top edge.

    An open door's outer face looks away from the robot, so the gripper goes over the door's top
    edge (``over``), drops beside the outer face with the hand still above the edge (``drop``),
    then follows the door round its hinge with a goal kept ahead of the panel (``sweep``) until it
    is within 0.03 rad of closed, and backs off (``retreat``).
    """

    name = "door"
    radius_m = 0.40  # contact distance from the hinge along the panel
    closed_rad = 0.05

    def _plan(self, env, task, instance):
        joint = self.fixture.joint("hinge").name
        # +1: hinge on the left, panel towards +x; -1: hinge on the right.
        sgn = 1.0 if self.fixture.level == "left_hinge" else -1.0
        hinge = np.array([-sgn * self.fixture.width_m / 2, 0.0])
        push_z = DOOR_TOP_Z_M - 0.012

        def along(theta):  # unit vector from the hinge to the free edge
            return np.array([sgn * np.cos(theta), -np.sin(theta)])

        def outward(theta):  # outer-face normal (towards the room when closed)
            return np.array([-sgn * np.sin(theta), -np.cos(theta)])

        def point(theta, gap_m, z):
            xy = hinge + self.radius_m * along(theta) + (PAD_HALF_DEPTH_M + gap_m) * outward(theta)
            return np.array([xy[0], xy[1], z])

        def orient(theta):  # hand's wide axis along the panel, so it clears the panel
            a = along(theta)
            return down_with_fingers_along(np.array([a[0], a[1], 0.0]))

        def angle(e):
            return e.joint_qpos(joint)

        return [
            Phase("over", lambda e: (point(angle(e), 0.05, DOOR_TOP_Z_M + 0.12), orient(angle(e))),
                  GRIPPER_CLOSED, tol_m=0.03, tol_rad=0.15, max_steps=80),
            Phase("drop", lambda e: (point(angle(e), 0.03, push_z), orient(angle(e))),
                  GRIPPER_CLOSED, tol_m=0.012, tol_rad=0.1, max_steps=50),
            # Lead the panel by 0.3 rad, but never aim far behind the closed door (the slab).
            Phase("sweep", lambda e: (point(max(angle(e) - 0.3, -0.05), 0.0, push_z),
                                      orient(angle(e))),
                  GRIPPER_CLOSED, until=lambda e: angle(e) <= self.closed_rad, max_steps=150,
                  max_step_m=0.04),
            Phase("retreat", lambda e: (point(0.0, 0.12, push_z + 0.05), orient(0.0)),
                  GRIPPER_CLOSED, tol_m=0.03, max_steps=40),
        ]


class MicrowaveExpert(Expert):
    """Press the microwave's start button with the fingertips pointing into it, then back off.

    Pointing down, the wrist above the fist would hit the panel before the fist reaches the
    button; pointing forward only the finger pads lead.

    Phases: ``back`` (16 cm in front of the button), ``turn`` (point forward), ``approach`` (6 cm
    in front), ``press`` (goal 3 cm behind the button
    face until the latch reports on), ``retreat`` (22 cm in front, past the task's 0.15 m).
    """

    name = "microwave"
    lateral_m = 0.02

    def _plan(self, env, task, instance):
        b = self.site_fix(env, self.fixture.site("button"))
        button_w = env.site_xpos(self.fixture.site("button"))

        def at(dy):
            # Off the button's centre, away from the door: the hand is 0.2 m wide along x and
            # would otherwise hit the door handle beside the panel.
            return np.array([b[0] + self.lateral_m, b[1] + dy, b[2]])

        def backed_off(e):
            return np.linalg.norm(e.eef_pos() - button_w) >= 0.18

        return [
            # Back off before turning the hand: the home pose is a few centimetres from the panel.
            Phase("back", lambda e: (at(-0.16), R_DOWN_FIX), GRIPPER_CLOSED, tol_m=0.03,
                  max_steps=40),
            Phase("turn", lambda e: (at(-0.16), R_FORWARD_FIX), GRIPPER_CLOSED, tol_m=0.02,
                  tol_rad=0.08, max_steps=60),
            Phase("approach", lambda e: (at(-0.06), R_FORWARD_FIX), GRIPPER_CLOSED, tol_m=0.006,
                  tol_rad=0.05, max_steps=40),
            Phase("press", lambda e: (at(0.03), R_FORWARD_FIX), GRIPPER_CLOSED,
                  until=lambda e: e.microwave_on, max_steps=60, max_step_m=0.01),
            Phase("retreat", lambda e: (at(-0.24), R_FORWARD_FIX), GRIPPER_CLOSED, until=backed_off,
                  max_steps=60),
        ]


class FaucetExpert(Expert):
    """Turn the faucet lever on by pushing it sideways near its tip.

    The lever turns about the vertical through its hub; the fist pushes it towards +x (positive
    angle) with a goal kept 0.3 rad ahead of the lever until the angle reaches 0.6 rad. Phases:
    ``above`` (beside the lever, 8 cm up), ``lower``, ``push``, ``lift``.
    """

    name = "faucet"
    radius_m = 0.10  # contact distance from the hub along the lever: the nearest safe point
    on_rad = 0.6
    fist_half_m = 0.011  # closed finger pads' half-width across the push
    # The lever is near the arm's full stretch: leaning the fist into the counter pulls the wrist
    # back towards the base.
    pitch_rad = np.radians(25.0)

    def _plan(self, env, task, instance):
        joint = self.fixture.joint("lever").name
        tip = self.site_fix(env, self.fixture.site("lever"))
        phi0 = env.joint_qpos(joint)
        # The tip site sits 0.10 m from the hub along (sin phi, -cos phi).
        hub = tip[:2] - 0.10 * np.array([np.sin(phi0), -np.cos(phi0)])
        z = tip[2] + 0.002

        def point(phi, gap_m, dz):
            radial = np.array([np.sin(phi), -np.cos(phi)])
            tangent = np.array([np.cos(phi), np.sin(phi)])
            xy = hub + self.radius_m * radial - (LEVER_RADIUS_M + self.fist_half_m + gap_m) * tangent
            return np.array([xy[0], xy[1], z + dz])

        R = pitched_down(self.pitch_rad)

        def angle(e):
            return e.joint_qpos(joint)

        return [
            Phase("above", lambda e: (point(angle(e), 0.03, 0.08), R),
                  GRIPPER_CLOSED, tol_m=0.015, tol_rad=0.1, max_steps=60),
            Phase("lower", lambda e: (point(angle(e), 0.03, 0.0), R),
                  GRIPPER_CLOSED, tol_m=0.008, tol_rad=0.1, max_steps=40),
            Phase("push", lambda e: (point(angle(e) + 0.3, 0.0, 0.0), R),
                  GRIPPER_CLOSED, until=lambda e: angle(e) >= self.on_rad, max_steps=80,
                  max_step_m=0.025),
            Phase("lift", lambda e: (point(angle(e), 0.03, 0.10), R),
                  GRIPPER_CLOSED, tol_m=0.02, max_steps=30),
        ]


class KnobExpert(Expert):
    """Turn a stove knob on by pushing the top of its grip bar sideways with the fist.

    The knob turns about the fixture's -y axis; a positive turn swings the top of its vertical
    grip bar towards -x. The fist starts on the bar's +x side, a little above the knob axis, and
    moves along -x to where the bar, turned to :attr:`goal_rad`, crosses that height; the phase
    ends once the knob passes :attr:`on_rad`. The fist leans into the counter so the hand trails
    clear of the counter slab's edge above the knob panel, and stays in front of the knob's disc
    (whose face is 10 mm behind the bar's front). Pointing the fingers into the counter to grasp
    the bar is out of reach at knob height (the wrist joint's limit). Phases: ``out`` (in front
    of the counter edge, above the knob), ``down``, ``in`` (beside the bar), ``push``, ``back``.
    """

    name = "knob"
    # Markov in what the policy observes: every phase ends on a tolerance the proportional law
    # reaches, the push is firm (no integral anywhere; the policy used to stall where one finished
    # a phase: the back-left knob's "down", every knob's push).
    pos_i_gain = 0.0
    on_rad = 0.6
    goal_rad = 0.85
    height_m = 0.011  # push height above the knob axis (the bar reaches 0.02 m)
    bar_half_m = 0.006
    fist_half_m = 0.011  # closed finger pads' half-width across the push
    depth_m = -0.046  # grip-site y: pads over the bar's front, clear of the disc
    pitch_rad = np.radians(10.0)

    def _plan(self, env, task, instance):
        joint = self.fixture.joint(instance.target_role).name
        kx, _, kz = self.site_fix(env, self.fixture.site(instance.target_role))
        R = pitched_down(self.pitch_rad)
        z = kz + self.height_m

        def beside(theta, gap_m, dz=0.0, y=self.depth_m):  # fist touching the bar's +x side
            x = kx - self.height_m * np.tan(theta) + self.bar_half_m / np.cos(theta) + self.fist_half_m
            return np.array([x + gap_m, y, z + dz])

        out_y = -0.12  # in front of the counter slab's edge
        return [
            # Out in front of the slab first: from the home pose a straight line cuts its edge.
            Phase("out", lambda e: (beside(0.0, 0.015, 0.15, out_y), R), GRIPPER_CLOSED,
                  tol_m=0.03, tol_rad=0.1, max_steps=60),
            # A waypoint in front of the slab: 2 cm is what the proportional law reaches at the
            # back-left knob, so the phase ends on its tolerance, not its step limit.
            Phase("down", lambda e: (beside(0.0, 0.015, 0.0, out_y), R), GRIPPER_CLOSED,
                  tol_m=0.02, tol_rad=0.08, max_steps=60),
            Phase("in", lambda e: (beside(0.0, 0.015), R), GRIPPER_CLOSED, tol_m=0.004,
                  tol_rad=0.05, max_steps=50, max_step_m=0.02),
            # Firm: the knob's friction stalls a proportional push short of the goal, and the
            # integral that used to finish it is state the policy cannot observe.
            Phase("push", lambda e: (beside(self.goal_rad, 0.0), R), GRIPPER_CLOSED,
                  until=lambda e: e.joint_qpos(joint) >= self.on_rad, max_steps=60,
                  max_step_m=0.01, firm_axis=(-1.0, 0.0, 0.0)),
            Phase("back", lambda e: (beside(0.0, 0.02, 0.0, out_y), R), GRIPPER_CLOSED,
                  tol_m=0.02, max_steps=30),
        ]
