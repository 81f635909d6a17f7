import numpy as np
import pytest

from manip.experts import (
    EXPERTS,
    ActionNoise,
    expert_start_pose,
    make_expert,
    noisy_action,
    run_expert_episode,
)
from manip.obs import OBS_KEYS, low_dim_obs
from ovmm.world.env import ACTION_DIM
from ovmm.world.tasks import TASKS, get_task


@pytest.fixture(scope="module")
def env():
    from ovmm.world.env import make_env

    e = make_env(0, 0)
    yield e
    e.close()


def test_registry_covers_every_task_and_lists_valid_names():
    assert set(EXPERTS) == set(TASKS)
    with pytest.raises(ValueError, match="valid tasks: .*close_drawer.*turn_on_stove"):
        make_expert("open_fridge")


@pytest.mark.parametrize("name", ["close_drawer", "turn_on_microwave", "turn_on_sink_faucet"])
def test_expert_succeeds_from_the_start_pose(env, name):
    task = get_task(name, env.kitchen)
    inst = task.sample(np.random.default_rng(0))
    pose = expert_start_pose(task, task.target_fixture(inst), inst.target_role)
    expert = make_expert(name)
    res = run_expert_episode(env, task, inst, expert, pose, task.horizon_steps, record=True)
    assert res.success and expert.done and expert.phase == "done"
    assert 0 < res.steps <= task.horizon_steps
    assert res.actions.shape == (res.steps, ACTION_DIM)
    assert np.all(res.actions[:, 7:] == 0.0)  # the base never moves
    assert res.states.shape == (res.steps, env.get_state().shape[0])
    assert res.dones[-1] == 1.0 and res.rewards[-1] == 1.0
    for key, width in OBS_KEYS.items():
        assert res.obs[key].shape == (res.steps, width)


def test_low_dim_obs_is_in_the_base_frame(env):
    task = get_task("close_drawer", env.kitchen)
    inst = task.sample(np.random.default_rng(1))
    env.reset()
    task.apply(env, inst)
    env.set_base_pose(task.oracle_pose(task.target_fixture(inst)))
    obs = low_dim_obs(env, task, inst)
    assert set(obs) == set(OBS_KEYS)
    # The open drawer's handle is straight ahead of a base that faces it, at handle height.
    assert abs(obs["target_pos_base"][1]) < 1e-3 and 0.3 < obs["target_pos_base"][0] < 0.6
    assert obs["target_pos_base"][2] == pytest.approx(0.79, abs=1e-3)
    assert 0.9 <= obs["target_joint_share"][0] <= 1.0
    assert np.linalg.norm(obs["eef_quat_base"]) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="valid"):
        low_dim_obs(env, task, inst, keys=("wrist_rgb",))


def test_microwave_latch_is_observed(env):
    task = get_task("turn_on_microwave", env.kitchen)
    inst = task.sample(np.random.default_rng(0))
    pose = expert_start_pose(task, task.target_fixture(inst), inst.target_role)
    res = run_expert_episode(env, task, inst, make_expert(task.name), pose, task.horizon_steps, record=True)
    latched = res.obs["target_latched"][:, 0]
    assert latched[0] == 0.0 and latched[-1] == 1.0
    assert np.all(np.diff(latched) >= 0)  # it stays on
    # The same flag the simulator state carries (its last value) before each action.
    assert np.array_equal(latched, res.states[:, -1])


def test_noisy_action_perturbs_the_arm_only_and_clips():
    a = np.zeros(ACTION_DIM)
    a[:3], a[6] = 0.99, 1.0
    rng = np.random.default_rng(0)
    out = noisy_action(a, ActionNoise(0.5, 0.2), rng)
    assert np.all(np.abs(out[:6]) <= 1.0) and np.any(out[3:6] != 0.0)
    assert np.array_equal(out[6:], a[6:])
    assert noisy_action(a, None, None) is a


def test_dart_episode_records_the_clean_expert_actions(env):
    task = get_task("close_drawer", env.kitchen)
    inst = task.sample(np.random.default_rng(0))
    pose = expert_start_pose(task, task.target_fixture(inst), inst.target_role)
    clean = run_expert_episode(env, task, inst, make_expert(task.name), pose, 40, record=True)
    noisy = run_expert_episode(env, task, inst, make_expert(task.name), pose, 40, record=True,
                               noise=ActionNoise(0.3, 0.1), rng=np.random.default_rng(1))
    # Same start, different visited states; the labels are the expert's (unclipped, its own law).
    assert np.array_equal(clean.obs["eef_pos_base"][0], noisy.obs["eef_pos_base"][0])
    assert not np.allclose(clean.obs["eef_pos_base"][5:], noisy.obs["eef_pos_base"][5:])
    assert np.all(np.linalg.norm(noisy.actions[:, :3], axis=1) <= 1.0 + 1e-9)
    with pytest.raises(ValueError, match="rng"):
        run_expert_episode(env, task, inst, make_expert(task.name), pose, 5, noise=ActionNoise(0.1))


def test_the_stove_push_is_a_function_of_what_the_policy_observes(env):
    # Every burner turns on from the oracle pose, and in the push phase the action does not
    # depend on how long the push has lasted (no integral): the same state gives the same action.
    task = get_task("turn_on_stove", env.kitchen)
    rng = np.random.default_rng(1)
    seen = set()
    while len(seen) < 4:
        inst = task.sample(rng)
        if inst.target_role in seen:
            continue
        seen.add(inst.target_role)
        pose = expert_start_pose(task, task.target_fixture(inst), inst.target_role)
        expert = make_expert("turn_on_stove")
        res = run_expert_episode(env, task, inst, expert, pose, task.horizon_steps)
        assert res.success, inst.target_role
    env.reset()
    task.apply(env, inst)
    env.set_base_pose(pose)
    expert = make_expert("turn_on_stove")
    expert.reset(env, task, inst)
    while expert.phase != "push":
        env.step(expert.act(env))
    first = expert.act(env)
    for _ in range(5):  # the push goes on; the state is put back, the step count is not
        state = env.get_state()
        expert.act(env)
        env.set_state(state)
    assert np.array_equal(expert.act(env), first)
    assert expert.phase == "push"
