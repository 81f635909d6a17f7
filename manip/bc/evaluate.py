"""Closed-loop evaluation of a bc-transformer checkpoint from the oracle base pose.

Episode ``k`` on layout ``L`` draws its instance (target, paraphrase, fixture start states) from
``numpy.random.default_rng([seed, task index, L, k])``, puts the base exactly at the task's
oracle pose and runs the policy through the one rollout loop of the harness's manipulation stage
(:func:`manip.loop.roll_out`): until the task predicate holds, the policy is done or the task's
horizon is reached.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from manip.loop import roll_out
from ovmm.world.env import make_env
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import TASKS, get_task

#: Layouts the demos are generated on.
TRAINING_LAYOUTS = (0, 1, 2, 3, 4)


def run_policy_episode(env, task, instance, policy, base_pose: BasePose) -> dict:
    """Reset to the instance at ``base_pose`` and run the policy as the harness does (:func:`roll_out`).

    Returns success, its sub-conditions, the steps, why it stopped and the contacts at the start.
    """
    env.reset()
    task.apply(env, instance)
    env.set_base_pose(base_pose)
    start_contacts = len(env.robot_kitchen_contacts())
    policy.reset(env, task, instance)
    result = roll_out(env, task, instance, policy, task.horizon_steps)
    return {"success": result.success, "conditions": result.outcome.conditions, "steps": result.steps,
            "stopped": result.stopped, "start_contacts": start_contacts}


def evaluate_policy(checkpoint, task: str, episodes: int, layouts=TRAINING_LAYOUTS, seed: int = 0,
                    pool: str = "train", out_path=None, policy=None, style: int = 0,
                    language: str = "nearest_training") -> dict:
    """Success rate of a checkpoint on one task from the oracle pose.

    Args:
        checkpoint: bc-transformer checkpoint.
        task: task name.
        episodes: episodes per layout.
        layouts: layout ids.
        seed: evaluation seed.
        pool: instruction pool the instances' paraphrases come from (``train`` or ``heldout``).
        out_path: JSON file to write the result to.
        policy: an already loaded policy to reuse (``checkpoint`` and ``language`` are then only
            recorded).
        style: the kitchens' style (the policy reads no images; the style changes only colours).
        language: the policy's language mode (:mod:`manip.bc.language`).

    Returns:
        ``{"task", "checkpoint", "seed", "pool", "episodes_per_layout", "success_rate",
        "per_layout": {layout: rate}, "episodes": [...], "elapsed_s"}``.
    """
    from manip.policies import make_policy

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {sorted(TASKS)}")
    policy = policy or make_policy("bc_transformer", checkpoint=checkpoint, language=language)
    t0 = time.time()
    rows = []
    for layout in layouts:
        env = make_env(layout, style)
        t = get_task(task, env.kitchen)
        for k in range(episodes):
            rng = np.random.default_rng([seed, sorted(TASKS).index(task), layout, k])
            inst = t.sample(rng, pool)
            pose = t.oracle_pose(t.target_fixture(inst), inst.target_role)
            res = run_policy_episode(env, t, inst, policy, pose)
            rows.append({"layout": layout, "episode": k, "instruction": inst.instruction,
                         "policy_instruction": getattr(policy, "grounded_instruction", None),
                         "target": inst.target, "target_role": inst.target_role, **res})
        env.close()
    per_layout = {str(lay): float(np.mean([r["success"] for r in rows if r["layout"] == lay]))
                  for lay in layouts}
    out = {"task": task, "checkpoint": str(checkpoint), "seed": seed, "pool": pool, "style": style,
           "language": getattr(policy, "language", language),
           "episodes_per_layout": episodes, "layouts": list(layouts),
           "success_rate": float(np.mean([r["success"] for r in rows])) if rows else 0.0,
           "per_layout": per_layout, "episodes": rows, "elapsed_s": round(time.time() - t0, 1)}
    if out_path is not None:
        Path(out_path).parent.mkdir(parents=True, exist_ok=True)
        Path(out_path).write_text(json.dumps(out, indent=2))
    return out
