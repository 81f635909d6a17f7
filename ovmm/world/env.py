"""robosuite environment: PandaOmron in a procedural kitchen, with an ego RGB-D camera.

This is the one module that touches robosuite. The class is a robosuite ``ManipulationEnv``
(registered with robosuite as ``OvmmKitchen``); it builds the robot, its OSC arm controller and the
kitchen arena through robosuite, and then runs its own control loop (:meth:`OvmmKitchen.step`):

* the arm is driven by robosuite's OSC_POSE controller (deltas in the base frame), whose torques
  are recomputed ``osc_updates_per_step`` times per control step (robosuite recomputes them every
  physics substep, which costs more Python time than the physics itself in a small kitchen);
* the base takes velocity commands ``(forward m/s, left m/s, yaw rad/s)`` in its own frame, sent
  straight to the base's velocity actuators (joint velocities in the world frame);
* the base pose can also be set exactly (:meth:`OvmmKitchen.set_base_pose`, "teleport").

Observations are not computed on every step; callers ask for what they need.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from pathlib import Path

import mujoco
import numpy as np
import robosuite
from robosuite.controllers import load_composite_controller_config
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import Arena
from robosuite.models.tasks import ManipulationTask

from ovmm.world import osc
from ovmm.world.camera import EGO_CAMERA, EGO_FOVY_DEG, EgoFrame, EgoRenderer
from ovmm.world.geometry import BasePose, wrap_angle
from ovmm.world.kitchen import Kitchen, build_kitchen
from ovmm.world.occupancy import Footprint

ROBOT = "PandaOmron"
BASE_BODY = "mobilebase0_base"
BASE_JOINTS = ("mobilebase0_joint_mobile_forward", "mobilebase0_joint_mobile_side",
               "mobilebase0_joint_mobile_yaw")
BASE_ACTUATORS = ("mobilebase0_actuator_mobile_forward", "mobilebase0_actuator_mobile_side",
                  "mobilebase0_actuator_mobile_yaw")
#: The base's collision box in the BasePose frame (from robosuite's omron_mobile_base.xml: a
#: 0.70 x 0.50 m box centred 0.01 m ahead of the yaw pivot).
ROBOT_FOOTPRINT = Footprint(x_min_m=-0.34, x_max_m=0.36, y_min_m=-0.25, y_max_m=0.25)
#: Ego camera mount in the base body frame: a head camera above the arm, looking forward and
#: down (lower or further back, the arm in its home pose hides the counter).
EGO_MOUNT_XYZ_M = (0.05, 0.0, 1.90)
EGO_PITCH_DOWN_RAD = math.radians(45.0)
ARM_ACTION_DIM = 6
ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
#: Arm postures a view memory's tour can be rendered in: ``home`` (as reset, the posture the
#: policy starts from: the gripper in the lower middle of the ego image) or ``stowed`` (folded
#: straight up over the torso, out of the camera's view, as a robot carries its arm on a tour).
ARM_POSTURES = ("home", "stowed")
ARM_STOWED_QPOS = (0.0, -1.7, 0.0, -0.3, 0.0, 3.0, 0.785)
#: env action = arm OSC delta (6) + gripper (1) + base velocity (3).
ACTION_DIM = ARM_ACTION_DIM + 1 + 3
#: What the position and velocity stages of mj_step read from mjData (see OvmmKitchen.step).
_FRESH_STATE = (mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_MOCAP_POS
                | mujoco.mjtState.mjSTATE_MOCAP_QUAT | mujoco.mjtState.mjSTATE_EQ_ACTIVE)
#: A microwave door at or below this angle counts as closed for the start button.
MICROWAVE_DOOR_CLOSED_RAD = 0.05


class _KitchenArena(Arena):
    """robosuite arena loaded from a generated kitchen MJCF file."""

    def __init__(self, xml_path: str):
        super().__init__(xml_path)


def _arena_file(kitchen: Kitchen) -> str:
    """Write the kitchen XML where robosuite can parse it (robosuite's MujocoXML wants a path)."""
    digest = hashlib.sha1(kitchen.xml.encode()).hexdigest()[:16]
    folder = Path(os.environ.get("OVMM_CACHE", Path(tempfile.gettempdir()) / "ovmm_cache"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"kitchen_l{kitchen.layout_id}_s{kitchen.style_id}_{digest}.xml"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(kitchen.xml)
        tmp.replace(path)
    return str(path)


class _ControlParts:
    """What :meth:`OvmmKitchen.step` needs from robosuite's robot, looked up once per controller build."""

    def __init__(self, robot, m: mujoco.MjModel, fast: bool):
        cc = robot.composite_controller
        self.cc, self.fast = cc, fast
        self.arm, self.torso = cc.part_controllers["right"], cc.part_controllers["torso"]
        self.gripper = cc.part_controllers["right_gripper"]
        self.gripper_model = cc.grippers["right_gripper"]
        self.action_dim = robot.action_dim
        self.arm_action = slice(*robot._action_split_indexes["right"])
        self.gripper_action = slice(*robot._action_split_indexes["right_gripper"])
        acts = robot._ref_actuators_indexes_dict
        self.grip_act = np.array(acts["right_gripper"])
        self.grip_lo, self.grip_hi = m.actuator_ctrlrange[self.grip_act].T.copy()
        self.arm_act = np.array(acts["right"])
        self.arm_lo, self.arm_hi = m.actuator_ctrlrange[self.arm_act].T.copy()
        self.torso_act = np.array(acts["torso"])
        # mj_step2 after mj_step1's stages reproduces mj_step for these integrators, not for RK4.
        self.step2_ok = int(m.opt.integrator) in (int(mujoco.mjtIntegrator.mjINT_EULER),
                                                  int(mujoco.mjtIntegrator.mjINT_IMPLICIT),
                                                  int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST))


class OvmmKitchen(ManipulationEnv):
    """PandaOmron in an ovmm kitchen (robosuite environment).

    Args:
        layout_id: kitchen layout (0-4 train, 5-9 held out).
        style_id: kitchen style (0-2 train, 3-4 held out).
        control_freq: control steps per second.
        osc_updates_per_step: how often per control step the arm's OSC torques are recomputed.
        fast_control: run the controllers through :mod:`ovmm.world.osc` (the same torques as
            robosuite's own, with less Python) and start a step from the kinematics the previous one
            left (see :meth:`step`); False runs robosuite's controllers and plain ``mj_step``. Both
            give bit-identical trajectories (``tests/ovmm/world/test_osc.py``).
    """

    def __init__(self, layout_id: int = 0, style_id: int = 0, control_freq: int = 20,
                 osc_updates_per_step: int = 2, fast_control: bool = True, **kwargs):
        self.kitchen = build_kitchen(layout_id, style_id)
        self.osc_updates_per_step = int(osc_updates_per_step)
        self.fast_control = bool(fast_control)
        self._parts = None
        self._fresh = self._check = None
        self.microwave_on = False
        self._ego: EgoRenderer | None = None
        self._ego_aliased: EgoRenderer | None = None  # tours' renderer (no multisampling)
        kwargs.setdefault("controller_configs", load_composite_controller_config(robot=ROBOT))
        super().__init__(
            robots=ROBOT,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            control_freq=control_freq,
            ignore_done=True,
            hard_reset=False,
            initialization_noise=None,
            lite_physics=True,
            render_camera=EGO_CAMERA,
            **kwargs,
        )

    # -- robosuite hooks --------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        self.robots[0].robot_model.set_base_xpos([0.0, 0.0, 0.0])
        arena = _KitchenArena(_arena_file(self.kitchen))
        self.model = ManipulationTask(mujoco_arena=arena,
                                      mujoco_robots=[r.robot_model for r in self.robots])
        base = self.model.worldbody.find(f".//body[@name='{BASE_BODY}']")
        c, s = math.cos(EGO_PITCH_DOWN_RAD), math.sin(EGO_PITCH_DOWN_RAD)
        base.append(_element("camera", name=EGO_CAMERA, mode="fixed",
                             pos=" ".join(map(str, EGO_MOUNT_XYZ_M)),
                             xyaxes=f"0 -1 0 {s} 0 {c}", fovy=str(EGO_FOVY_DEG)))

    def _setup_references(self):
        super()._setup_references()
        m = self.sim.model._model
        self._base_qpos = np.array([m.joint(j).qposadr[0] for j in BASE_JOINTS])
        self._arm_qpos = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._base_qvel = np.array([m.joint(j).dofadr[0] for j in BASE_JOINTS])
        self._base_act = np.array([m.actuator(a).id for a in BASE_ACTUATORS])
        n, updates = self.n_substeps, max(1, min(self.osc_updates_per_step, self.n_substeps))
        self._chunks = [n // updates + (1 if i < n % updates else 0) for i in range(updates)]
        # Velocity actuators push with kv * (ctrl - qvel) against the joints' dry friction, so a
        # commanded speed is offset by frictionloss / kv (feed-forward) to be reached.
        kv = m.actuator_gainprm[self._base_act, 0]
        self._base_friction_offset = m.dof_frictionloss[self._base_qvel] / kv
        yaw = m.joint(BASE_JOINTS[2])
        # The yaw pivot, in the base body frame: the BasePose reference point.
        self._pivot_body = np.array(m.jnt_pos[yaw.id][:2])
        names = tuple(f.name for f in self.kitchen.fixtures)
        index = {n: i for i, n in enumerate(names)}
        self._fixture_names = names
        geom_fixture = np.full(m.ngeom, -1, dtype=np.int16)
        for g in range(m.ngeom):
            prefix = m.geom(g).name.split("__")[0]
            if prefix in index:
                geom_fixture[g] = index[prefix]
        self._geom_fixture = geom_fixture
        robot_bodies = {b for b in range(m.nbody)
                        if m.body(b).name.startswith(("robot0_", "mobilebase0_", "gripper0_"))}
        self._robot_geom = np.isin(m.geom_bodyid, list(robot_bodies))
        self._gripper_geom = np.array([m.body(m.geom_bodyid[g]).name.startswith("gripper0_")
                                       for g in range(m.ngeom)])
        mws = self.kitchen.fixtures_of("microwave")
        self._microwave = mws[0] if mws else None
        if self._microwave is not None:
            self._button_geom = m.geom(f"{self._microwave.name}__button").id
            self._button_site = m.site(self._microwave.site("button")).id
            self._grip_site = m.site("gripper0_right_grip_site").id
            self._mw_door_qpos = m.joint(self._microwave.joint("door").name).qposadr[0]
        # Every reset comes through here; only a recompiled model needs new GL contexts (making
        # one costs about 0.5 s, a memory tour resets the env first).
        if any(r is not None and r.model is not m for r in (self._ego, self._ego_aliased)):
            self._close_ego()
        self._fresh = self._check = None  # sized for the model

    def _reset_internal(self):
        super()._reset_internal()
        self.microwave_on = False

    def reward(self, action=None):
        """Ovmm tasks judge success themselves (``ovmm.world.tasks``); there is no reward."""
        return 0.0

    # -- model access -----------------------------------------------------------------------
    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model."""
        return self.sim.model._model

    @property
    def mj_data(self) -> mujoco.MjData:
        """The live MuJoCo data."""
        return self.sim.data._data

    @property
    def n_substeps(self) -> int:
        """Physics substeps per control step."""
        return int(round(self.control_timestep / self.model_timestep))

    def joint_qpos(self, joint_name: str) -> float:
        """Position of a one-dof joint."""
        return float(self.mj_data.qpos[self.mj_model.joint(joint_name).qposadr[0]])

    def set_joint_qpos(self, joint_name: str, value: float) -> None:
        """Set a one-dof joint's position (zeroing its velocity) and update kinematics."""
        j = self.mj_model.joint(joint_name)
        self.mj_data.qpos[j.qposadr[0]] = value
        self.mj_data.qvel[j.dofadr[0]] = 0.0
        mujoco.mj_forward(self.mj_model, self.mj_data)

    # -- base -------------------------------------------------------------------------------
    def base_pose(self) -> BasePose:
        """Current base pose (yaw pivot, heading) in the world frame, read from the base joints."""
        q = self.mj_data.qpos[self._base_qpos]
        # The robot's root sits at the world origin, unrotated; slides act before the yaw hinge.
        return BasePose(float(q[0] + self._pivot_body[0]), float(q[1] + self._pivot_body[1]),
                        wrap_angle(float(q[2])))

    def set_base_pose(self, pose: BasePose) -> None:
        """Teleport the base exactly to ``pose`` (velocities zeroed, kinematics updated)."""
        d = self.mj_data
        # Slides act before the yaw hinge, so the pivot sits at (q_fwd, q_side) + pivot offset.
        d.qpos[self._base_qpos] = [pose.x_m - self._pivot_body[0],
                                   pose.y_m - self._pivot_body[1], pose.heading_rad]
        d.qvel[self._base_qvel] = 0.0
        d.ctrl[self._base_act] = 0.0
        mujoco.mj_forward(self.mj_model, d)
        # The arm's OSC goal is held in the base frame; re-anchor it at the new pose.
        self.robots[0].composite_controller.reset()

    def _base_ctrl(self, base_cmd: np.ndarray) -> np.ndarray:
        if not base_cmd.any():
            return np.zeros(3)
        v_fwd, v_left, yaw_rate = base_cmd
        h = float(self.mj_data.qpos[self._base_qpos[2]])
        c, s = math.cos(h), math.sin(h)
        qvel = np.array([c * v_fwd - s * v_left, s * v_fwd + c * v_left, yaw_rate])
        moving = np.abs(qvel) > 1e-6
        return qvel + np.where(moving, np.sign(qvel) * self._base_friction_offset, 0.0)

    # -- stepping ---------------------------------------------------------------------------
    def step(self, action):
        """Advance one control step.

        ``action`` is ``[arm OSC delta (6), gripper (1), base forward m/s, base left m/s, base yaw
        rad/s]``. Returns nothing: ask for observations, contacts or task state separately.
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        p = self._control_parts()
        m, d = self.mj_model, self.mj_data
        if self.fast_control:
            # HybridMobileBase.set_goal, less the base controller's goal (the base is driven
            # directly below) and the full action vector.
            p.arm.set_goal_update_mode("achieved")  # arm mode: the goal is relative to the achieved pose
            p.arm.set_goal(action[:ARM_ACTION_DIM])
            p.torso.set_goal(np.zeros(1))
            p.gripper.set_goal(osc.format_gripper_action(p.gripper_model,
                                                         action[ARM_ACTION_DIM:ARM_ACTION_DIM + 1]))
        else:
            full = np.zeros(p.action_dim)
            full[p.arm_action] = action[:ARM_ACTION_DIM]
            full[p.gripper_action] = action[ARM_ACTION_DIM:ARM_ACTION_DIM + 1]
            full[-1] = -1.0  # arm mode: the OSC goal is relative to the achieved pose
            p.cc.set_goal(full)
        # The gripper is a position actuator and the base takes velocity targets: both are set
        # once per control step. The arm's OSC torques and the torso's holding torque are
        # recomputed ``osc_updates_per_step`` times.
        d.ctrl[p.grip_act] = np.minimum(np.maximum(p.gripper.run_controller(), p.grip_lo), p.grip_hi)
        d.ctrl[self._base_act] = self._base_ctrl(action[ARM_ACTION_DIM + 1:])
        arm, torso = p.arm, p.torso
        # mj_step starts with the position and velocity stages that the previous step's closing
        # mj_forward already computed (a third of a substep here); when the state is still the one
        # it saw, the first substep runs only the rest (mj_step2), which gives the same result.
        skip = self.fast_control and p.step2_ok and self._still_fresh()
        for chunk in self._chunks:
            if self.fast_control:  # CompositeController.update_state without the name lookups
                arm.update_origin(d.site_xpos[arm._center_site].copy(),
                                  d.site_xmat[arm._center_site].reshape(3, 3).copy())
            else:
                p.cc.update_state()
            # np.clip's Python wrapper costs more than these two ufuncs (same result).
            d.ctrl[p.arm_act] = np.minimum(np.maximum(arm.run_controller(), p.arm_lo), p.arm_hi)
            d.ctrl[p.torso_act] = torso.run_controller()
            if skip:
                mujoco.mj_step2(m, d)
                chunk, skip = chunk - 1, False
            if chunk:
                mujoco.mj_step(m, d, nstep=chunk)
            self._update_latches()
        # mj_step leaves positions one substep ahead of the kinematics it computed; bring sites,
        # bodies and contacts up to date so every reading after a step matches a restored state.
        mujoco.mj_forward(m, d)
        if p.step2_ok:
            self._fresh = self._fresh_key(self._fresh)
        self.timestep += 1
        self.cur_time += self.control_timestep

    def _fresh_key(self, out: np.ndarray | None = None) -> np.ndarray:
        """Everything the position and velocity stages read from mjData (time, joints, mocap, equalities)."""
        m = self.mj_model
        if out is None:
            out = np.empty(mujoco.mj_stateSize(m, _FRESH_STATE))
        mujoco.mj_getState(m, self.mj_data, out, _FRESH_STATE)
        return out

    def _still_fresh(self) -> bool:
        """Whether mjData still holds the state of this env's last closing mj_forward.

        Code that edits the model, or that writes a state and then restores it bit for bit without an
        mj_forward in between, must call mj_forward itself (as every method here does).
        """
        if self._fresh is None:
            return False
        self._check = self._fresh_key(self._check)
        return bool((self._check == self._fresh).all())

    def _control_parts(self) -> _ControlParts:
        """The robot's controllers and actuator indexes, refreshed when robosuite rebuilds them."""
        cc = self.robots[0].composite_controller
        p = self._parts
        if p is None or p.cc is not cc or p.fast is not self.fast_control:
            parts = [cc.part_controllers[k] for k in ("right", "torso", "right_gripper")]
            if self.fast_control:
                osc.install(parts)
                if not isinstance(parts[0], osc.FastOSC):
                    raise ValueError("fast_control needs robosuite's OSC arm controller in the configuration "
                                     "ovmm.world.osc reproduces; pass fast_control=False")
            else:
                osc.uninstall(parts)
            p = self._parts = _ControlParts(self.robots[0], self.mj_model, self.fast_control)
        return p

    def _update_latches(self) -> None:
        if self._microwave is None or self.microwave_on:
            return
        d = self.mj_data
        if d.qpos[self._mw_door_qpos] > MICROWAVE_DOOR_CLOSED_RAD or d.ncon == 0:
            return
        # Contacts are only worth scanning with the gripper near the button.
        if np.sum((d.site_xpos[self._grip_site] - d.site_xpos[self._button_site]) ** 2) > 0.15 ** 2:
            return
        pairs = d.contact.geom[: d.ncon]
        button = pairs == self._button_geom
        other = np.where(button[:, 0], pairs[:, 1], pairs[:, 0])
        if np.any(button.any(axis=1) & self._gripper_geom[other]):
            self.microwave_on = True

    # -- state ------------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Full simulator state (time, qpos, qvel, act, ctrl) plus the microwave latch."""
        m, d = self.mj_model, self.mj_data
        size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION)
        state = np.empty(size)
        mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return np.concatenate([state, [float(self.microwave_on)]])

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from :meth:`get_state` exactly."""
        m, d = self.mj_model, self.mj_data
        size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION)
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (size + 1,):
            raise ValueError(f"state must have {size + 1} values for this kitchen, got "
                             f"{state.shape[0]}")
        mujoco.mj_setState(m, d, state[:size], mujoco.mjtState.mjSTATE_INTEGRATION)
        self.microwave_on = bool(state[size])
        mujoco.mj_forward(m, d)

    # -- sensing ----------------------------------------------------------------------------
    @property
    def fixture_names(self) -> tuple[str, ...]:
        """Fixture names in segmentation-index order."""
        return self._fixture_names

    def render_ego(self, antialias: bool = True) -> EgoFrame:
        """Render the ego RGB-D frame at the current state.

        ``antialias=False`` draws the colour pass without multisampling (about 1.7x faster; the
        RGB differs along edges, depth and segmentation do not; see :class:`EgoRenderer`).
        """
        return self._ego_renderer(antialias).render(self.mj_data, self.base_pose())

    def _ego_renderer(self, antialias: bool) -> EgoRenderer:
        if antialias:
            if self._ego is None:
                self._ego = EgoRenderer(self.mj_model, self._geom_fixture, self._fixture_names)
            return self._ego
        if self._ego_aliased is None:
            self._ego_aliased = EgoRenderer(self.mj_model, self._geom_fixture, self._fixture_names,
                                            antialias=False)
        return self._ego_aliased

    def _close_ego(self) -> None:
        for name in ("_ego", "_ego_aliased"):
            renderer = getattr(self, name, None)
            if renderer is not None:
                renderer.close()
                setattr(self, name, None)

    def render_ego_at(self, poses: list[BasePose], arm: str = "current",
                      antialias: bool = True) -> list[EgoFrame]:
        """Ego frames as seen from other base poses, leaving the simulator exactly as it was.

        Only the base joints' positions move between renders (kinematics recomputed), and with
        ``arm="stowed"`` (one of :data:`ARM_POSTURES`) the arm joints take
        :data:`ARM_STOWED_QPOS` first (``"current"`` leaves the arm as it is); the full state is
        restored afterwards, also when a render raises or the caller is interrupted. The arm
        controller is not touched (its goal is anchored at the robot's real pose), so the steps
        that follow are the same as without these renders, and exact replay holds. ``antialias``
        is :meth:`render_ego`'s.
        """
        return self._at_poses(poses, arm, lambda: self.render_ego(antialias))

    def segment_ego_at(self, poses: list[BasePose], arm: str = "current") -> list[np.ndarray]:
        """:meth:`render_ego_at`'s segmentations alone ((H, W) int16 fixture indices), same contract."""
        renderer = self._ego_renderer(antialias=False)  # segmentation is the same bits either way
        return self._at_poses(poses, arm, lambda: renderer.render_segmentation(self.mj_data))

    def _at_poses(self, poses: list[BasePose], arm: str, render):
        if arm not in ("current", "stowed"):
            raise ValueError(f"unknown arm posture {arm!r}; allowed: ['current', 'stowed']")
        m, d = self.mj_model, self.mj_data
        state = self.get_state()
        out = []
        try:
            if arm == "stowed":
                d.qpos[self._arm_qpos] = ARM_STOWED_QPOS
            for pose in poses:
                d.qpos[self._base_qpos] = [pose.x_m - self._pivot_body[0],
                                           pose.y_m - self._pivot_body[1], pose.heading_rad]
                mujoco.mj_forward(m, d)
                out.append(render())
        finally:
            self.set_state(state)
        return out

    def robot_kitchen_contacts(self) -> list[tuple[str, str]]:
        """(robot geom, kitchen geom) name pairs in contact now, floor excluded."""
        m, d = self.mj_model, self.mj_data
        out = []
        floor = m.geom("floor").id
        for i in range(d.ncon):
            g1, g2 = d.contact[i].geom1, d.contact[i].geom2
            if self._robot_geom[g1] != self._robot_geom[g2] and floor not in (g1, g2):
                rg, kg = (g1, g2) if self._robot_geom[g1] else (g2, g1)
                out.append((m.geom(rg).name, m.geom(kg).name))
        return out

    def site_xpos(self, site_name: str) -> np.ndarray:
        """World position of a site."""
        return self.mj_data.site_xpos[self.mj_model.site(site_name).id].copy()

    def eef_pos(self) -> np.ndarray:
        """World position of the gripper's grip site."""
        return self.site_xpos("gripper0_right_grip_site")

    def close(self):
        """Release renderers and the simulator."""
        self._close_ego()
        super().close()


def _element(tag: str, **attrs):
    import xml.etree.ElementTree as ET

    return ET.Element(tag, {k: str(v) for k, v in attrs.items()})


def make_env(layout_id: int, style_id: int, **kwargs) -> OvmmKitchen:
    """Build the kitchen environment through robosuite's registry."""
    return robosuite.make("OvmmKitchen", layout_id=layout_id, style_id=style_id, **kwargs)
