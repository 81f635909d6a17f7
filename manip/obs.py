"""Low-dimensional observations shared by demonstrations and the manipulation policy.

Every pose is in the robot base frame: origin at the base's yaw pivot on the floor
(``env.base_pose()``), x forward, y left, z up (height above the floor). Orientations are unit
quaternions ``(x, y, z, w)`` with ``w >= 0`` (robosuite's order, one sign so the encoding is
continuous) for the gripper, and the first two columns of the rotation matrix ("6D") for the
target site, which is continuous everywhere.
"""

from __future__ import annotations

import mujoco
import numpy as np

from manip.experts.base import GRIP_SITE, base_rotation_w

ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("gripper0_right_finger_joint1", "gripper0_right_finger_joint2")

#: The observation set (key -> width); demos store exactly these keys.
OBS_KEYS: dict[str, int] = {
    "eef_pos_base": 3,
    "eef_quat_base": 4,
    "gripper_qpos": 2,
    "joint_qpos": 7,
    "target_pos_base": 3,
    "target_rot6d_base": 6,
    "target_joint_pos": 1,
    "target_joint_share": 1,
    "target_latched": 1,
}
#: The first shipped policy's observation set (before ``target_latched``).
V1_OBS_KEYS = tuple(k for k in OBS_KEYS if k != "target_latched")


def target_site_and_joint(task, instance) -> tuple[str, str]:
    """The site and joint an instance acts on (the microwave's button has no joint: its door's)."""
    fixture = task.target_fixture(instance)
    role = instance.target_role
    site_role = role if role in dict(fixture.sites) else "handle"
    joint_role = role if role in fixture.joint_roles else fixture.joint_roles[0]
    return fixture.site(site_role), fixture.joint(joint_role).name


def latched(env, task, instance) -> bool:
    """Whether the instance's target has latched on (only the microwave's start button latches)."""
    return task.target_fixture(instance).type == "microwave" and bool(env.microwave_on)


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    wxyz = np.empty(4)
    mujoco.mju_mat2Quat(wxyz, np.ascontiguousarray(R).ravel())
    if wxyz[0] < 0:
        wxyz = -wxyz
    return np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])


def low_dim_obs(env, task, instance, keys=tuple(OBS_KEYS)) -> dict[str, np.ndarray]:
    """Observation dict (float32 arrays) for the current simulator state; see :data:`OBS_KEYS`."""
    m, d = env.mj_model, env.mj_data
    pose = env.base_pose()
    R_b = base_rotation_w(env)
    origin = np.array([pose.x_m, pose.y_m, 0.0])
    site, joint = target_site_and_joint(task, instance)
    fixture = task.target_fixture(instance)
    spec = next(j for _, j in fixture.joints if j.name == joint)
    lo, hi = spec.range
    q = env.joint_qpos(joint)
    grip = m.site(GRIP_SITE).id
    target = m.site(site).id
    R_target = R_b.T @ d.site_xmat[target].reshape(3, 3)
    values = {
        "eef_pos_base": R_b.T @ (d.site_xpos[grip] - origin),
        "eef_quat_base": _quat_xyzw(R_b.T @ d.site_xmat[grip].reshape(3, 3)),
        "gripper_qpos": [env.joint_qpos(j) for j in FINGER_JOINTS],
        "joint_qpos": [env.joint_qpos(j) for j in ARM_JOINTS],
        "target_pos_base": R_b.T @ (d.site_xpos[target] - origin),
        "target_rot6d_base": R_target[:, :2].T.ravel(),
        "target_joint_pos": [q],
        # For the symmetric faucet lever "open" is turning either way from its centre.
        "target_joint_share": [abs(q) / hi if lo < 0 else (q - lo) / (hi - lo)],
        # The microwave's start latch (its display lights up): the expert's press ends on it, and
        # without it the hand's pose alone cannot tell "press further" from "pressed, back off".
        "target_latched": [float(latched(env, task, instance))],
    }
    unknown = set(keys) - set(values)
    if unknown:
        raise ValueError(f"unknown observation keys {sorted(unknown)}; valid: {list(OBS_KEYS)}")
    return {k: np.asarray(values[k], dtype=np.float32) for k in keys}
