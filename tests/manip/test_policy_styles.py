"""The policy reads no images: a kitchen's style (colours only) cannot change what it does."""

import numpy as np


def test_the_same_episode_in_every_style_is_the_same_rollout():
    from manip.bc.evaluate import run_policy_episode
    from manip.policies import make_policy
    from manip.settings import SHIPPED_POLICY
    from ovmm.world.env import make_env
    from ovmm.world.tasks import get_task

    policy = make_policy("bc_transformer", checkpoint=str(SHIPPED_POLICY))
    finals = []
    for style in (0, 3):  # a training style and a held-out one
        env = make_env(2, style)
        try:
            task = get_task("turn_on_stove", env.kitchen)
            inst = task.sample(np.random.default_rng(7))
            pose = task.oracle_pose(task.target_fixture(inst), inst.target_role)
            result = run_policy_episode(env, task, inst, policy, pose)
            finals.append((result["success"], result["steps"], env.get_state()))
        finally:
            env.close()
    (s0, n0, x0), (s3, n3, x3) = finals
    assert (s0, n0) == (s3, n3) and np.array_equal(x0, x3)
