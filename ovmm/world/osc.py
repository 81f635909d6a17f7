"""Fast paths for robosuite's arm OSC, torso joint-position and gripper controllers: same law, less Python.

robosuite's ``Controller.update`` looks every site up by name, builds full-width Jacobians twice
(once per ``get_site_jac*`` call, again for each site velocity), slices the mass matrix with fancy
indexing and goes through ``np.clip``'s and the transform helpers' Python wrappers. The classes here
compute the same quantities with the same floating-point operations in the same order, with one
``mj_jacSite`` per site, buffers and slices. Goal bookkeeping (the ``new_update`` flag, the origin
pose the goal is expressed in) is robosuite's, and so are the jitted ``orientation_error``,
``opspace_matrices`` and ``nullspace_torques``: the torques equal robosuite's bit for bit, so
episodes recorded with robosuite's own controllers replay exactly (``tests/ovmm/world/test_osc.py``).

:func:`install` switches live controllers to these classes (their state kept); :func:`uninstall`
switches them back.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import robosuite.utils.transform_utils as T
from robosuite.controllers.parts.arm.osc import OperationalSpaceController
from robosuite.controllers.parts.generic.joint_pos import JointPositionController
from robosuite.controllers.parts.gripper.simple_grip import SimpleGripController
from robosuite.models.grippers.panda_gripper import PandaGripper
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error


def _axisangle2quat(vec: np.ndarray) -> np.ndarray:
    """Same as robosuite's ``axisangle2quat`` with ``np.linalg.norm`` written out (the same sqrt of a dot)."""
    angle = np.sqrt(vec.dot(vec))
    if math.isclose(angle, 0.0):
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = vec / angle
    q = np.zeros(4)
    q[3] = np.cos(angle / 2.0)
    q[:3] = axis * np.sin(angle / 2.0)
    return q


_PANDA_FINGER_SIGNS = np.array([-1.0, 1.0])


def format_gripper_action(gripper, action: np.ndarray) -> np.ndarray:
    """``gripper.format_action(action)``; robosuite's ``PandaGripper`` version without ``np.clip``."""
    if type(gripper) is not PandaGripper:
        return gripper.format_action(action)
    assert len(action) == gripper.dof
    step = gripper.current_action + _PANDA_FINGER_SIGNS * gripper.speed * np.sign(action)
    gripper.current_action = np.minimum(np.maximum(step, -1.0), 1.0)
    return gripper.current_action


def _span(index) -> slice:
    """``index`` as a slice; the fast path needs contiguous dofs."""
    index = [int(i) for i in index]
    if index != list(range(index[0], index[0] + len(index))):
        raise ValueError(f"fast controllers need contiguous joint indexes, got {index}")
    return slice(index[0], index[0] + len(index))


class _FastScale:
    """Same as robosuite's ``Controller.scale_action`` without ``np.clip``'s Python wrapper (same result)."""

    def scale_action(self, action):
        """Clip ``action`` to the input range and map it linearly onto the output range."""
        if self.action_scale is None:
            return super().scale_action(action)
        action = np.minimum(np.maximum(action, self.input_min), self.input_max)
        return (action - self.action_input_transform) * self.action_scale + self.action_output_transform


class _FastState(_FastScale):
    """State reading shared by the fast controllers (robosuite's ``Controller.update``, cheaper)."""

    def _init_fast(self) -> None:
        m = self.sim.model._model
        self._m, self._d = m, self.sim.data._data
        self._qpos_span, self._qvel_span = _span(self.qpos_index), _span(self.qvel_index)
        self._full_m = np.zeros((m.nv, m.nv))

    def _read_joints(self) -> None:
        d, qv = self._d, self._qvel_span
        # Fresh arrays, as robosuite makes: initial_joint and goals may alias an earlier reading.
        self.joint_pos = d.qpos[self._qpos_span].copy()
        self.joint_vel = d.qvel[qv].copy()
        mujoco.mj_fullM(self._m, self._full_m, d.qM)
        # Fortran order, as robosuite's fancy indexing leaves it: robosuite's jitted OSC maths
        # rounds differently for the other layout.
        self.mass_matrix = np.array(self._full_m[qv, qv], order="F")

    def update(self, force=False):
        """Same as robosuite's ``Controller.update``: refresh the state unless it is current."""
        if not (self.new_update or force):
            return
        if force or not self.lite_physics:
            self.sim.forward()
        self._read_reference()
        self._read_joints()
        self.new_update = False

    def _read_reference(self) -> None:
        pass


class FastOSC(_FastState, OperationalSpaceController):
    """Same as robosuite's ``OperationalSpaceController`` with a cheaper state update and torque computation.

    Covers the configuration ovmm runs (fixed impedance, delta or absolute input in the base or world
    frame, one reference site, no interpolators); :func:`supported` says whether a controller fits.
    """

    def _init_fast(self) -> None:
        super()._init_fast()
        m = self._m
        self._ref_site = m.site(self.ref_name).id
        self._center_site = m.site(f"{self.naming_prefix}{self.part_name}_center").id
        self._jacp, self._jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        self._cjacp, self._cjacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))

    def _read_reference(self) -> None:
        d, sid, qv = self._d, self._ref_site, self._qvel_span
        jacp, jacr = self._jacp, self._jacr
        self.ref_pos[:] = d.site_xpos[sid]
        self.ref_ori_mat[:, :] = d.site_xmat[sid].reshape(3, 3)
        mujoco.mj_jacSite(self._m, d, jacp, jacr, sid)
        self.ref_pos_vel[:] = np.dot(jacp, d.qvel)
        self.ref_ori_vel[:] = np.dot(jacr, d.qvel)
        self.J_pos[:, :] = jacp[:, qv]
        self.J_ori[:, :] = jacr[:, qv]
        self.J_full[:3] = self.J_pos
        self.J_full[3:] = self.J_ori

    def set_goal(self, action):
        """Same as robosuite's ``OperationalSpaceController.set_goal``, step for step.

        The common case (fixed impedance, delta input in the base frame, goal relative to the
        achieved pose, a goal already set) shares one inverse origin pose between the position and
        orientation goals; anything else goes to robosuite's own code.
        """
        if (self.impedance_mode != "fixed" or self.input_type != "delta" or self.input_ref_frame != "base"
                or self._goal_update_mode != "achieved" or self.goal_pos is None or self.goal_ori is None
                or self.position_limits is not None or self.orientation_limits is not None):
            return super().set_goal(action)
        self.update()
        scaled_delta = self.scale_action(action)
        # world_to_origin_frame and goal_origin_to_eef_pose, with their common inverse computed once.
        origin_inv = T.pose_inv(T.make_pose(self.origin_pos, self.origin_ori))
        world_frame = np.eye(4)
        world_frame[:3, 3] = self.ref_pos
        self.goal_pos = origin_inv.dot(world_frame)[:3, 3] + scaled_delta[0:3]
        delta_ori = scaled_delta[3:6] if self.use_ori is True else np.zeros(3)
        curr_goal_ori = origin_inv.dot(T.make_pose(self.ref_pos, self.ref_ori_mat))[:3, :3]
        self.goal_ori = np.dot(T.quat2mat(_axisangle2quat(delta_ori)), curr_goal_ori)

    def run_controller(self):
        """Same as robosuite's ``OperationalSpaceController.run_controller``, step for step."""
        self.update()
        d = self._d
        if self.input_ref_frame == "base":
            desired_world_pos = self.origin_pos + np.dot(self.origin_ori, self.goal_pos)
            desired_world_ori = np.dot(self.origin_ori, self.goal_ori)
        else:
            desired_world_pos, desired_world_ori = self.goal_pos, self.goal_ori
        ori_error = orientation_error(desired_world_ori, self.ref_ori_mat)
        position_error = desired_world_pos - self.ref_pos
        # The arm's mount site: one Jacobian call for both of its velocities.
        cjacp, cjacr = self._cjacp, self._cjacr
        mujoco.mj_jacSite(self._m, d, cjacp, cjacr, self._center_site)
        vel_pos_error = -(self.ref_pos_vel - np.dot(cjacp, d.qvel))
        desired_force = position_error * self.kp[0:3] + vel_pos_error * self.kd[0:3]
        vel_ori_error = -(self.ref_ori_vel - np.dot(cjacr, d.qvel))
        desired_torque = ori_error * self.kp[3:6] + vel_ori_error * self.kd[3:6]
        mass = self.mass_matrix
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(
            mass, self.J_full, self.J_pos, self.J_ori)
        if self.uncoupling:
            wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
        else:
            wrench = np.dot(lambda_full, np.concatenate([desired_force, desired_torque]))
        self.torques = np.dot(self.J_full.T, wrench) + d.qfrc_bias[self._qvel_span]
        self.torques += nullspace_torques(mass, nullspace_matrix, self.initial_joint, self.joint_pos,
                                          self.joint_vel)
        self.new_update = True
        return self.torques


class FastJointPosition(_FastState, JointPositionController):
    """Same as robosuite's ``JointPositionController`` (the torso's hold) with a cheaper state update."""

    def run_controller(self):
        """Same as robosuite's ``JointPositionController.run_controller``, step for step."""
        if self.goal_qpos is None:
            self.set_goal(np.zeros(self.control_dim))
        self.update()
        position_error = np.array(self.goal_qpos) - self.joint_pos
        desired_torque = position_error * self.kp + (-self.joint_vel) * self.kd
        if self.use_torque_compensation:
            self.torques = np.dot(self.mass_matrix, desired_torque) + self._d.qfrc_bias[self._qvel_span]
        else:
            self.torques = desired_torque
        self.new_update = True
        return self.torques


class FastGrip(_FastScale, SimpleGripController):
    """Same as robosuite's ``SimpleGripController`` with its actuator mapping computed once."""

    def _init_fast(self) -> None:
        self._d = self.sim.data._data
        self._qpos_span, self._qvel_span = _span(self.qpos_index), _span(self.qvel_index)
        ctrl_range = np.stack([self.actuator_min, self.actuator_max], axis=-1)
        self._bias = 0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0])
        self._weight = 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])

    def update(self, force=False):
        """Same as robosuite's ``GripperController.update``: refresh the joint state unless it is current."""
        if self.new_update or force:
            self.joint_pos = self._d.qpos[self._qpos_span].copy()
            self.joint_vel = self._d.qvel[self._qvel_span].copy()
            self.new_update = False

    def set_goal(self, action, set_qpos=None):
        """Same as robosuite's ``SimpleGripController.set_goal``, step for step."""
        self.update()
        assert len(action) == self.control_dim, (
            f"Delta qpos must be equal to the control dimension of the robot! Expected {self.control_dim}, "
            f"got {len(action)}")
        self.goal_qvel = self.scale_action(action) if self.use_action_scaling else action

    def run_controller(self):
        """Same as robosuite's ``SimpleGripController.run_controller``, step for step."""
        if self.goal_qvel is None:
            self.set_goal(np.zeros(self.control_dim))
        self.update()
        desired_qvel = np.array(self.goal_qvel)
        self.vels = self._bias + self._weight * desired_qvel if self.use_action_scaling else desired_qvel
        self.new_update = True
        return self.vels


_FAST = {OperationalSpaceController: FastOSC, JointPositionController: FastJointPosition,
         SimpleGripController: FastGrip}
_SLOW = {v: k for k, v in _FAST.items()}


def supported(controller) -> bool:
    """Whether ``controller`` is a robosuite controller whose configuration the fast path reproduces."""
    cls = _SLOW.get(type(controller), type(controller))
    try:
        _span(controller.qpos_index), _span(controller.qvel_index)
    except (ValueError, IndexError, TypeError):
        return False
    if cls is OperationalSpaceController:
        return (controller.num_ref_sites == 1 and controller.interpolator_pos is None
                and controller.interpolator_ori is None)
    if cls is JointPositionController:
        return controller.interpolator is None and controller.ref_name is None
    if cls is SimpleGripController:
        return controller.interpolator is None
    return False


def install(controllers) -> None:
    """Switch supported robosuite controllers (in place, state kept) to their fast classes."""
    for c in controllers:
        fast = _FAST.get(type(c))
        if fast is not None and supported(c):
            c.__class__ = fast
            c._init_fast()


def uninstall(controllers) -> None:
    """Switch fast controllers back to robosuite's own classes (state kept)."""
    for c in controllers:
        slow = _SLOW.get(type(c))
        if slow is not None:
            c.__class__ = slow
