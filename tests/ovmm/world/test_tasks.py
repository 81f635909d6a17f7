import numpy as np
import pytest

from ovmm.world.camera import is_visible
from ovmm.world.env import ROBOT_FOOTPRINT, make_env
from ovmm.world.layouts import LAYOUTS
from ovmm.world.tasks import TASKS, TaskInstance, get_task


def _instance(env, name, seed=0, target=None):
    task = get_task(name, env.kitchen)
    inst = task.sample(np.random.default_rng(seed), target=target)
    task.apply(env, inst)
    return task, inst


@pytest.mark.parametrize("name", sorted(TASKS))
def test_task_has_docstring_pools_and_templates(name):
    cls = TASKS[name]
    doc = cls.__doc__
    assert "Success" in doc and "Randomised" in doc and "Instructions" in doc
    assert len(cls.train_instructions) >= 5 and len(cls.heldout_instructions) >= 5
    assert set(cls.train_instructions).isdisjoint(cls.heldout_instructions)


def test_unknown_task_lists_valid_ones(env_cache):
    with pytest.raises(ValueError, match="valid tasks: .*close_drawer"):
        get_task("open_fridge", env_cache(0).kitchen)
    task = get_task("close_drawer", env_cache(0).kitchen)
    with pytest.raises(ValueError, match="valid targets"):
        task.sample(np.random.default_rng(0), target="sink_r0m4")
    with pytest.raises(ValueError, match="valid: \\['train', 'heldout'\\]"):
        task.sample(np.random.default_rng(0), pool="test")


def test_same_seed_same_instance(env_cache):
    k = env_cache(1).kitchen
    for name in TASKS:
        a = get_task(name, k).sample(np.random.default_rng(7), "heldout")
        b = get_task(name, k).sample(np.random.default_rng(7), "heldout")
        assert a == b
        assert a.instruction in [t.format(**_slots(a)) for t in TASKS[name].heldout_instructions]


def _slots(inst):
    side = inst.instruction.split()
    out = {"burner": "", "side": "", "side_phrase": ""}
    for s in ("left", "middle", "right"):
        if s in side:
            out["side"] = s
            out["side_phrase"] = {"left": "on the left", "middle": "in the middle",
                                  "right": "on the right"}[s]
    for b in ("front left", "front right", "back left", "back right"):
        if b in inst.instruction:
            out["burner"] = b
    return out


def _drive(env, joint, value):
    env.set_joint_qpos(joint, value)


@pytest.mark.parametrize("name", ["close_drawer", "close_single_door", "turn_on_sink_faucet",
                                  "turn_on_stove"])
def test_predicate_false_at_reset_true_at_goal(env_cache, name):
    env = env_cache(0)
    task, inst = _instance(env, name, seed=3)
    assert not task.success(env, inst)
    fixture = task.target_fixture(inst)
    joint = fixture.joint(inst.target_role)
    goal = {"close_drawer": 0.0, "close_single_door": 0.0, "turn_on_sink_faucet": 0.8,
            "turn_on_stove": 0.6}[name]
    _drive(env, joint.name, goal)
    assert task.success(env, inst)
    if name == "turn_on_stove":  # another knob does not count
        env.set_joint_qpos(joint.name, 0.0)
        other = next(r for r in fixture.joint_roles if r != inst.target_role)
        env.set_joint_qpos(fixture.joint(other).name, 0.6)
        assert not task.success(env, inst)


@pytest.mark.parametrize("name", ["close_drawer_disambig", "close_drawer_disambig_three"])
def test_disambig_only_the_named_drawer_counts(env_cache, name):
    env = env_cache(0)
    for seed in range(4):
        env.reset()
        task, inst = _instance(env, name, seed=seed)
        assert not task.success(env, inst)
        assert len(inst.others) == len(task.sides) - 1
        target = task.target_fixture(inst).joint("slide").name
        wrong = env.kitchen.fixture(inst.others[0]).joint("slide").name
        _drive(env, wrong, 0.0)
        assert not task.success(env, inst)  # closing the other drawer is a failure
        _drive(env, target, 0.0)
        assert not task.success(env, inst)  # ... even if the named one is closed too
        _drive(env, wrong, 0.38)
        assert task.success(env, inst)


def _reach(env, target_world, steps, gain=8.0):
    """Drive the gripper towards a world point with OSC position deltas (base frame)."""
    heading = env.base_pose().heading_rad
    c, s = np.cos(heading), np.sin(heading)
    for _ in range(steps):
        err = target_world - env.eef_pos()
        local = np.array([c * err[0] + s * err[1], -s * err[0] + c * err[1], err[2]])
        action = np.zeros(10)
        action[:3] = np.clip(gain * local, -1, 1)
        action[6] = 1.0  # gripper closed: a fist for pressing
        env.step(action)


def test_microwave_latches_on_button_contact_and_needs_backing_off(env_cache):
    env = env_cache(0)
    task, inst = _instance(env, "turn_on_microwave")
    fixture = task.target_fixture(inst)
    env.set_base_pose(task.oracle_pose(fixture))
    button = env.site_xpos(fixture.site("button"))
    facing = np.array([np.cos(fixture.facing_heading_rad), np.sin(fixture.facing_heading_rad), 0])
    assert not task.success(env, inst)
    _reach(env, button - 0.12 * facing, 60)
    assert not env.microwave_on
    _reach(env, button + 0.03 * facing, 60)
    assert env.microwave_on
    assert not task.success(env, inst)  # still touching the button
    _reach(env, button - 0.25 * facing, 60)
    assert task.success(env, inst)


def test_microwave_does_not_latch_with_door_open(env_cache):
    env = env_cache(0)
    task, inst = _instance(env, "turn_on_microwave")
    fixture = task.target_fixture(inst)
    env.set_joint_qpos(fixture.joint("door").name, 1.2)
    env.set_base_pose(task.oracle_pose(fixture))
    button = env.site_xpos(fixture.site("button"))
    facing = np.array([np.cos(fixture.facing_heading_rad), np.sin(fixture.facing_heading_rad), 0])
    _reach(env, button + 0.03 * facing, 80)
    assert not env.microwave_on


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_oracle_poses_are_free_and_see_their_target(env_cache, layout):
    from nav.planner import make_planner
    from nav.settings import OmplPlannerSettings

    env = env_cache(layout)
    occ = env.kitchen.occupancy
    planner = make_planner(OmplPlannerSettings(), occ, ROBOT_FOOTPRINT)  # its default clearance
    for name in sorted(TASKS):
        task = get_task(name, env.kitchen)
        for fixture in task.candidates():
            env.reset()
            inst = task.sample(np.random.default_rng(0), target=fixture.name)
            task.apply(env, inst)
            pose = task.oracle_pose(fixture, inst.target_role)
            assert not occ.footprint_collides(pose, ROBOT_FOOTPRINT), (name, fixture.name)
            assert planner.is_valid(pose), (name, fixture.name)
            env.set_base_pose(pose)
            assert not env.robot_kitchen_contacts(), (name, fixture.name)
            assert is_visible(fixture.name, env.render_ego()), (name, fixture.name)
        if task.named():  # disambiguation start: every open drawer in view
            pose = task.start_view_pose(inst)
            assert not occ.footprint_collides(pose, ROBOT_FOOTPRINT)
            assert planner.is_valid(pose)
            env.set_base_pose(pose)
            frame = env.render_ego()
            assert all(is_visible(f.name, frame) for f in task.candidates()), name


def test_outcomes_name_their_conditions_and_instances_keep_their_slots():
    env = make_env(0, 0)
    try:
        env.reset()
        task = get_task("close_drawer_disambig_three", env.kitchen)
        inst = task.sample(np.random.default_rng(0), target=task.named()["middle"].name)
        assert dict(inst.slots) == {"side": "middle", "side_phrase": "in the middle"}
        assert "close the middle drawer" in task.paraphrases(inst)
        assert TaskInstance.from_dict(inst.to_dict()) == inst
        old = {k: v for k, v in inst.to_dict().items() if k != "slots"}  # a record from before slots
        assert TaskInstance.from_dict(old).slots == ()
        task.apply(env, inst)
        out = task.evaluate(env, inst)
        assert out.conditions == {"named_closed": False, "others_open": True} and not out.success
        env.set_joint_qpos(task.named()["middle"].joint("slide").name, 0.0)
        assert task.evaluate(env, inst).conditions == {"named_closed": True, "others_open": True}
        assert task.success(env, inst)
        env.set_joint_qpos(task.named()["left"].joint("slide").name, 0.0)  # closed the wrong one too
        out = task.evaluate(env, inst)
        assert out.conditions == {"named_closed": True, "others_open": False} and not out.success
        stove = get_task("turn_on_stove", env.kitchen)
        s_inst = stove.sample(np.random.default_rng(1))
        burner = s_inst.target_role.removeprefix("knob_").replace("_", " ")
        assert dict(s_inst.slots) == {"burner": burner} and burner in s_inst.instruction
        assert all(burner in p for p in stove.paraphrases(s_inst, "heldout"))
    finally:
        env.close()
