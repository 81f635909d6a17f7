"""Policy rollouts: the fixed policy run from base poses around each oracle, with the binary outcome.

This is the success signal the placers' issue asks for: MoFlo's per-sample weight (1 where the
policy succeeds from the target pose, 0.3 otherwise, :func:`moflo.corpus.join_rollout_weights`),
N2M's successful poses and the score-only scorer's labels.

For each (task, layout, target fixture) the first rollout starts at the oracle pose itself
(``offset_index`` 0: what the weights use) and the others at poses drawn uniformly from a box
in the oracle's own frame (forward, left, heading), rejected until collision-free on the static
occupancy map. Odd offsets draw from a smaller "near" box (the tight tasks' success basins are
only ~0.1-0.2 m wide, so a wide box alone yields almost no successes for N2M to fit).
With ``source="sampler"`` every start pose is instead one draw of the layout-aware sampler
(:func:`ovmm.world.sampler.layout_aware_candidates`: free floor 0.3-1.3 m in front of the
fixture, heading within +-60 deg), the distribution the score-only placer ranks at inference,
so its scorer is trained on outcomes where it will be asked.

Every rollout draws a fresh instance (start state, paraphrase) from
``default_rng([seed, task index, layout, target index, k])``, so a row is reproducible on its own.

Output: one JSON line per rollout (``rollouts.jsonl``, read with :mod:`ovmm.rollout_file`); an
interrupted run resumes, skipping the rows already written, and never writes one twice.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from manip.basin import offset_pose
from manip.bc.evaluate import run_policy_episode
from ovmm.rollout_file import read_rollouts, rollout_key
from ovmm.world.geometry import BasePose
from ovmm.world.sampler import layout_aware_candidates
from ovmm.world.tasks import TASKS, get_task

log = logging.getLogger(__name__)

TRAINING_LAYOUTS = (0, 1, 2, 3, 4)
_MAX_DRAWS = 200


@dataclass(frozen=True)
class RolloutBox:
    """Uniform box of start poses in the oracle pose's frame (half ranges)."""

    forward_half_m: float = 0.3
    lateral_half_m: float = 0.3
    heading_half_rad: float = math.radians(20.0)
    # the box odd offset indices draw from
    near_forward_half_m: float = 0.1
    near_lateral_half_m: float = 0.1
    near_heading_half_rad: float = math.radians(7.0)

    def halves(self, offset_index: int) -> tuple[float, float, float]:
        """(forward, lateral, heading) half ranges for one offset index (odd: the near box)."""
        if offset_index % 2 == 1:
            return self.near_forward_half_m, self.near_lateral_half_m, self.near_heading_half_rad
        return self.forward_half_m, self.lateral_half_m, self.heading_half_rad


def _start_pose(oracle: BasePose, halves: tuple[float, float, float], rng: np.random.Generator,
                free) -> BasePose:
    fwd, lat, head = halves
    for _ in range(_MAX_DRAWS):
        pose = offset_pose(oracle, float(rng.uniform(-fwd, fwd)), float(rng.uniform(-lat, lat)),
                           float(rng.uniform(-head, head)))
        if free(pose):
            return pose
    raise RuntimeError(f"no collision-free start pose within {halves} of {oracle} after {_MAX_DRAWS} draws")


SOURCES = ("box", "sampler")


def run_rollouts(tasks, layouts, per_target: int, out_path: str | Path, checkpoint=None, seed: int = 0,
                 box: RolloutBox = RolloutBox(), policy=None, progress: bool = False,
                 source: str = "box") -> list[dict]:
    """Run (or resume) the rollouts; returns every row of ``out_path``.

    Args:
        tasks: Task names.
        layouts: Layout ids (style 0).
        per_target: Rollouts per (task, layout, target fixture), the first from the oracle pose.
        out_path: The ``rollouts.jsonl`` to write (appended to when it exists).
        checkpoint: bc-transformer checkpoint (default: the shipped one).
        seed: Root seed.
        box: Start-pose box around the oracle.
        policy: An already built policy (``checkpoint`` is then only recorded).
        progress: Print one line per (task, layout).
        source: ``box`` (the oracle, then the box around it) or ``sampler`` (layout-aware
            sampler draws only); keep one source per file.
    """
    from manip.policies import make_policy
    from ovmm.world.env import ROBOT_FOOTPRINT, make_env

    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        raise ValueError(f"unknown tasks {unknown}; valid tasks: {sorted(TASKS)}")
    if source not in SOURCES:
        raise ValueError(f"unknown rollout source {source!r}; valid sources: {list(SOURCES)}")
    if per_target < 1:
        raise ValueError(f"per_target must be at least 1, got {per_target}")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    meta_path = out_path.with_suffix(".meta.json")
    if out_path.is_file() and meta_path.is_file():  # resuming: the rows must come from the same draws
        before = {"source": "box", **json.loads(meta_path.read_text())}  # files older than --source
        now = {"seed": seed, "source": source, "box": asdict(box)}
        differ = {k: (before.get(k), v) for k, v in now.items() if before.get(k) != v}
        if differ:
            raise ValueError(f"{out_path} holds rollouts of other settings {differ} (file vs now); "
                             "write to another --out")
    rows = read_rollouts(out_path)
    if out_path.is_file() and len(out_path.read_text().splitlines()) != len(rows):
        out_path.write_text("".join(json.dumps(r) + "\n" for r in rows))  # drop a torn last line
    done = {rollout_key(r) for r in rows}
    policy = policy or make_policy("bc_transformer", checkpoint=checkpoint)
    for layout in layouts:
        env = make_env(layout, 0)
        try:
            occupancy = env.kitchen.occupancy

            def free(pose: BasePose, occupancy=occupancy) -> bool:
                return not occupancy.footprint_collides(pose, ROBOT_FOOTPRINT)

            for name in tasks:
                t0, n0 = time.time(), len(rows)
                task = get_task(name, env.kitchen)
                for ti, fixture in enumerate(task.candidates()):
                    for k in range(per_target):
                        key = (name, layout, fixture.name, k)
                        if key in done:
                            continue
                        rng = np.random.default_rng([seed, sorted(TASKS).index(name), layout, ti, k])
                        inst = task.sample(rng, "train", target=fixture.name)
                        oracle = task.oracle_pose(fixture, inst.target_role)
                        if source == "sampler":
                            kind = "sampler"
                            draws = layout_aware_candidates(fixture, occupancy, ROBOT_FOOTPRINT, rng, 1)
                            if not len(draws):
                                raise RuntimeError(f"the layout-aware sampler found no free pose for "
                                                   f"{fixture.name}")
                            pose = BasePose.from_array(draws[0])
                        else:
                            kind = "oracle" if k == 0 else ("near" if k % 2 else "wide")
                            pose = oracle if k == 0 else _start_pose(oracle, box.halves(k), rng, free)
                        result = run_policy_episode(env, task, inst, policy, pose)
                        row = {"task": name, "layout": layout, "target": fixture.name,
                               "target_role": inst.target_role, "offset_index": k,
                               "box": kind,
                               "instruction": inst.instruction, "pose": pose.to_dict(),
                               "oracle": oracle.to_dict(), **result}
                        with out_path.open("a") as f:
                            f.write(json.dumps(row) + "\n")
                        rows.append(row)
                        done.add(key)
                if progress:
                    new = rows[n0:]
                    rate = np.mean([r["success"] for r in new]) if new else float("nan")
                    log.info(f"{name} layout {layout}: {len(new)} rollouts, success {rate:.2f}, "
                             f"{time.time() - t0:.0f} s")
        finally:
            env.close()
    meta_path.write_text(json.dumps({"tasks": list(tasks), "layouts": list(layouts), "per_target": per_target,
                                "seed": seed, "source": source, "box": asdict(box),
                                "checkpoint": str(checkpoint),
                                "rows": len(rows)}, indent=2))
    return rows


def main(argv=None) -> int:
    """``ovmm data rollouts [--tasks ...] [--layouts ...] [--per-target N] [--out PATH]``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # progress lines
    from ovmm.bootstrap import prepare_process

    prepare_process()
    p = argparse.ArgumentParser(prog="ovmm data rollouts", description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=["turn_on_microwave", "close_drawer", "close_single_door",
                                                  "turn_on_sink_faucet", "turn_on_stove",
                                                  "close_drawer_disambig"])
    p.add_argument("--layouts", nargs="+", type=int, default=list(TRAINING_LAYOUTS))
    p.add_argument("--per-target", type=int, default=8)
    p.add_argument("--checkpoint", default="artifacts/policy/bc_transformer.pt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--source", choices=SOURCES, default="box",
                   help="start poses: the oracle and a box around it, or layout-aware sampler draws")
    p.add_argument("--out", default="runs/rollouts/rollouts.jsonl")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)  # a small policy: more threads only contend with other jobs
    rows = run_rollouts(args.tasks, args.layouts, args.per_target, args.out, args.checkpoint, args.seed,
                        progress=True, source=args.source)
    log.info(f"{len(rows)} rollouts in {args.out}, success {np.mean([r['success'] for r in rows]):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
