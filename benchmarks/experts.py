"""Scripted-expert success: a task x layout table of successes out of N seeded episodes.

Run: ``python benchmarks/experts.py [--tasks all|a,b] [--layouts 0,1,2,3,4] [--episodes 20]
[--workers 2]``. Episode ``i`` of a task draws its instance from ``default_rng(i)`` and starts from
the expert start pose (the task's oracle pose; see ``manip.experts.expert_start_pose``), capped at
the task's ``horizon_steps``. Target: at least 95 % per cell on the training layouts.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np

from ovmm.world.layouts import TRAIN_LAYOUTS  # importing ovmm sets the rendering backend
from ovmm.world.tasks import TASKS


def _run_layout(job):
    from manip.experts import expert_start_pose, make_expert, run_expert_episode
    from ovmm.world.env import make_env
    from ovmm.world.tasks import get_task

    layout, tasks, episodes = job
    env = make_env(layout, 0)
    out = {}
    for name in tasks:
        task = get_task(name, env.kitchen)
        ok, steps, failed = 0, [], []
        for i in range(episodes):
            inst = task.sample(np.random.default_rng(i))
            pose = expert_start_pose(task, task.target_fixture(inst), inst.target_role)
            res = run_expert_episode(env, task, inst, make_expert(name), pose, task.horizon_steps)
            ok += res.success
            steps.append(res.steps)
            if not res.success:
                failed.append(i)
        out[name] = (ok, float(np.mean(steps)), failed)
    env.close()
    return layout, out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--tasks", default="all")
    p.add_argument("--layouts", default=",".join(map(str, TRAIN_LAYOUTS)))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--show-failures", action="store_true")
    args = p.parse_args(argv)
    tasks = sorted(TASKS) if args.tasks == "all" else args.tasks.split(",")
    layouts = [int(x) for x in args.layouts.split(",")]
    t = time.perf_counter()
    jobs = [(lay, tasks, args.episodes) for lay in layouts]
    with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
        results = dict(pool.map(_run_layout, jobs))
    width = max(len(n) for n in tasks)
    print(f"expert successes / {args.episodes} (mean steps) from the expert start pose")
    print(f"{'task':<{width}} " + " ".join(f"{'L' + str(lay):>11}" for lay in layouts) + "   total")
    for name in tasks:
        cells = [results[lay][name] for lay in layouts]
        row = " ".join(f"{ok:>3} ({mean:5.0f})" for ok, mean, _ in cells)
        total = sum(ok for ok, _, _ in cells)
        print(f"{name:<{width}} {row}   {total}/{args.episodes * len(layouts)}")
        if args.show_failures:
            for lay, (_, _, failed) in zip(layouts, cells, strict=True):
                if failed:
                    print(f"    layout {lay} failed seeds {failed}")
    print(f"wall time {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    main()
