"""The fast control path reproduces robosuite's controllers and mj_step bit for bit."""

import mujoco
import numpy as np
import pytest
from robosuite.controllers.parts.arm.osc import OperationalSpaceController
from robosuite.controllers.parts.generic.joint_pos import JointPositionController

from ovmm.world import osc
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import get_task


def _rollout(env, mode, seed, n_steps=40):
    """Random arm, gripper and base actions, a teleport and a state restore on the way.

    The hand is pushed forward and down, so that it hits the open drawer's tray (contacts).
    ``mode`` is True (fast path), False (robosuite's controllers, plain mj_step) or "mixed" (the
    path switched every step on the live controllers). Returns the per-step ctrl, state and
    contact count.
    """
    env.fast_control = mode is not False
    env.reset()
    task = get_task("close_drawer", env.kitchen)
    inst = task.sample(np.random.default_rng(seed))
    task.apply(env, inst)
    env.set_base_pose(task.oracle_pose(task.target_fixture(inst)))
    rng = np.random.default_rng(seed)
    rows, saved = [], None
    for i in range(n_steps):
        if mode == "mixed":
            env.fast_control = bool(i % 2)
        if i == n_steps // 4:
            saved = env.get_state()
        if i == n_steps // 2:
            p = env.base_pose()
            env.set_base_pose(BasePose(p.x_m + 0.05, p.y_m - 0.03, p.heading_rad + 0.1))
        if i == 3 * n_steps // 4:
            env.set_state(saved)
        action = np.concatenate([rng.uniform(-1, 1, 7), rng.uniform(-0.2, 0.2, 3)])
        action[:3] = np.clip(action[:3] + [1.0, 0.0, -1.0], -1.0, 1.0)
        if i % 5 == 0:
            action[:7] = 0.0  # no rotation: robosuite's zero-angle branch
        env.step(action)
        rows.append(np.concatenate([env.mj_data.ctrl, env.get_state(), [env.mj_data.ncon]]))
    return np.array(rows)


@pytest.fixture
def recorded(monkeypatch):
    """Every arm and torso torque vector the controllers return, and the number of mj_step2 calls."""
    out = {"arm": [], "torso": [], "step2": 0}

    def record(cls, key):
        run = cls.run_controller

        def wrapped(self):
            torques = run(self)
            out[key].append(np.array(torques))
            return torques

        monkeypatch.setattr(cls, "run_controller", wrapped)

    for cls, key in ((OperationalSpaceController, "arm"), (osc.FastOSC, "arm"),
                     (JointPositionController, "torso"), (osc.FastJointPosition, "torso")):
        record(cls, key)
    step2 = mujoco.mj_step2

    def counted(m, d):
        out["step2"] += 1
        step2(m, d)

    monkeypatch.setattr(mujoco, "mj_step2", counted)
    return out


def _take(rec):
    got = {k: np.array(rec[k]) for k in ("arm", "torso")}, rec["step2"]
    rec.update(arm=[], torso=[], step2=0)
    return got


def test_fast_path_matches_robosuite_bit_for_bit(env_cache, recorded):
    env = env_cache(2)
    try:
        ref = _rollout(env, False, seed=0)
        ref_torques, ref_step2 = _take(recorded)
        assert (ref[:, -1] > 0).sum() >= 5  # contacts: the constraint solver and its warm start too
        assert type(env._control_parts().arm) is OperationalSpaceController
        for mode in (True, "mixed"):
            got = _rollout(env, mode, seed=0)
            torques, step2 = _take(recorded)
            assert type(env._control_parts().arm) is (osc.FastOSC if env.fast_control else
                                                      OperationalSpaceController)
            # Two OSC updates per step. The fast path reuses the closing mj_forward of the step
            # before on every step but the first, the teleport and the restore ("mixed": odd ones).
            assert len(torques["arm"]) == len(ref_torques["arm"]) == 2 * len(ref)
            assert ref_step2 == 0 and step2 == (len(ref) // 2 if mode == "mixed" else len(ref) - 3)
            for k in ("arm", "torso"):
                np.testing.assert_array_equal(torques[k], ref_torques[k], err_msg=f"{mode} {k}")
            np.testing.assert_array_equal(got, ref, err_msg=str(mode))
    finally:
        env.fast_control = True


def test_stale_kinematics_fall_back_to_full_step(env_cache, recorded):
    env = env_cache(2)
    env.step(np.zeros(10))
    env.step(np.zeros(10))
    _take(recorded)
    # A joint written behind the env's back: the next step must not reuse the old kinematics.
    env.mj_data.qpos[env.mj_model.joint("robot0_joint1").qposadr[0]] += 0.01
    env.step(np.zeros(10))
    assert _take(recorded)[1] == 0
    env.step(np.zeros(10))
    assert _take(recorded)[1] == 1


def test_unsupported_configuration_is_left_to_robosuite(env_cache):
    arm = env_cache(2)._control_parts().arm
    assert osc.supported(arm)
    arm.interpolator_pos = object()
    try:
        assert not osc.supported(arm)
    finally:
        arm.interpolator_pos = None
