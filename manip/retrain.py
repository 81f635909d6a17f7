"""The fixed policy's whole retraining, demos to evaluation, resumable: ``python -m manip.retrain``.

Steps, each skipped when its output exists (so a killed run continues where it stopped; the demo
files and the training resume inside a step too):

1. demos (:func:`manip.demos.generate_demos`), as :data:`DEMO_FILES` lists them: clean demos of
   every task, then DART-perturbed ones (the env executes the expert's action plus noise, the file
   records the clean action) where the policy needs to see recoveries. The files are generated
   ``--jobs`` at a time, one process each.
2. merge (:func:`manip.demos.merge_demos`) into ``demos.hdf5``.
3. train (:func:`manip.bc.train.train_policy`) into ``train/`` (``policy.pt`` at the end).
4. evaluate (:func:`manip.bc.evaluate.evaluate_policy`) from the oracle pose, every task, on the
   training and the held-out instruction pools, into ``eval/<pool>/<task>.json``, and
   ``summary.json`` with the per-task, per-layout and per-pool tables.

The shipped policy's card (``artifacts/policy/bc_transformer.json``) records what a run gave.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ovmm.world.layouts import TRAIN_LAYOUTS as TRAINING_LAYOUTS

log = logging.getLogger(__name__)
#: Workers start fresh: the parent may hold torch's threads and a GL context by then.
_SPAWN = multiprocessing.get_context("spawn")

#: DART noise of the perturbed demos (OSC input units: 1 = 0.05 m / 0.5 rad).
DART_POS_STD, DART_ROT_STD = 0.3, 0.1


@dataclass(frozen=True)
class DemoFile:
    """One demo file: tasks, demos per (task, layout), seed, and whether actions are perturbed."""

    name: str
    tasks: tuple[str, ...]
    per_layout: int
    seed: int
    dart: bool


#: The demo files of the recipe (1 450 demos): 20 clean demos per task and layout, and DART demos
#: where the clean ones left the policy stalling (microwave, door, stove). A demo's draw depends on
#: (seed, task, layout, attempt) only, not on the file it is in, so the stove's files can be
#: remade alone when its expert changes.
DEMO_FILES = (
    DemoFile("clean", ("close_drawer", "close_drawer_disambig", "close_single_door", "turn_on_microwave",
                       "turn_on_sink_faucet"), 20, 0, False),
    DemoFile("clean_stove", ("turn_on_stove",), 20, 0, False),
    DemoFile("dart_microwave_door", ("turn_on_microwave", "close_single_door"), 30, 1, True),
    DemoFile("dart_stove", ("turn_on_stove",), 30, 2, True),
    DemoFile("dart_rest", ("turn_on_sink_faucet", "close_drawer", "close_drawer_disambig"), 10, 3, True),
)
EVAL_TASKS = ("close_drawer", "close_drawer_disambig", "close_single_door", "turn_on_microwave",
              "turn_on_sink_faucet", "turn_on_stove")
FIVE_TASKS = ("close_drawer", "close_single_door", "turn_on_microwave", "turn_on_sink_faucet",
              "turn_on_stove")


def _generate(spec: DemoFile, path: str) -> tuple[str, dict, float]:
    from ovmm.bootstrap import prepare_process

    prepare_process(text=False)
    from manip.demos import generate_demos
    from manip.experts import ActionNoise

    t0 = time.perf_counter()
    noise = ActionNoise(DART_POS_STD, DART_ROT_STD) if spec.dart else None
    counts = generate_demos(spec.tasks, TRAINING_LAYOUTS, spec.per_layout, path, seed=spec.seed,
                            progress=False, noise=noise)
    return spec.name, counts, time.perf_counter() - t0


def _evaluate(checkpoint: str, task: str, pool: str, episodes: int, path: str) -> dict:
    from ovmm.bootstrap import prepare_process

    prepare_process()
    from manip.bc.evaluate import evaluate_policy

    return evaluate_policy(checkpoint, task, episodes, layouts=TRAINING_LAYOUTS, seed=0, pool=pool,
                           out_path=path)


def retrain(out_dir: str | Path, config: str = "cpu_small_v2", jobs: int = 2,
            episodes_per_layout: int = 4) -> dict:
    """Run (or continue) every step into ``out_dir``; returns the summary written there."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings_path = out / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.is_file() else {}

    def note(step: str, seconds: float) -> None:
        timings[step] = round(timings.get(step, 0.0) + seconds, 1)
        timings_path.write_text(json.dumps(timings, indent=2))

    merged = out / "demos.hdf5"
    if not merged.is_file():
        files = {spec.name: out / f"demos_{spec.name}.hdf5" for spec in DEMO_FILES}
        with ProcessPoolExecutor(max_workers=jobs, mp_context=_SPAWN) as pool:
            futures = [pool.submit(_generate, spec, str(files[spec.name])) for spec in DEMO_FILES]
            for future in futures:
                name, counts, seconds = future.result()
                note(f"demos_{name}_s", seconds)
                log.info("demos %s: %s in %.0f s", name, counts, seconds)
        from manip.demos import merge_demos

        t0 = time.perf_counter()
        tmp = out / "demos.tmp.hdf5"
        tmp.unlink(missing_ok=True)
        merge_demos([files[spec.name] for spec in DEMO_FILES], tmp)
        tmp.replace(merged)
        note("merge_s", time.perf_counter() - t0)
    policy = out / "train" / "policy.pt"
    if not policy.is_file():
        from ovmm.bootstrap import prepare_process

        prepare_process()
        from manip.bc.train import train_policy

        t0 = time.perf_counter()
        train_policy(config, merged, out / "train", progress=True)
        note("train_s", time.perf_counter() - t0)
    t0 = time.perf_counter()
    todo = [(task, pool) for pool in ("train", "heldout") for task in EVAL_TASKS
            if not (out / "eval" / pool / f"{task}.json").is_file()]
    if todo:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=_SPAWN) as executor:
            futures = [executor.submit(_evaluate, str(policy), task, pool, episodes_per_layout,
                                       str(out / "eval" / pool / f"{task}.json")) for task, pool in todo]
            for future in futures:
                future.result()
        note("evaluate_s", time.perf_counter() - t0)
    summary = summarise(out / "eval")
    summary["timings_s"] = timings
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def summarise(eval_dir: str | Path) -> dict:
    """Per pool and task: success rate and per-layout rates; the five-task mean per pool."""
    eval_dir = Path(eval_dir)
    table: dict[str, dict] = {}
    for pool_dir in sorted(p for p in eval_dir.iterdir() if p.is_dir()):
        rows = {}
        for f in sorted(pool_dir.glob("*.json")):
            r = json.loads(f.read_text())
            rows[r["task"]] = {"success_rate": r["success_rate"], "per_layout": r["per_layout"],
                               "episodes": len(r["episodes"])}
        five = [rows[t]["success_rate"] for t in FIVE_TASKS if t in rows]
        table[pool_dir.name] = {"per_task": rows,
                                "mean_five_tasks": sum(five) / len(five) if five else None}
    return table


def main(argv=None) -> int:
    """``python -m manip.retrain --out DIR``: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for every step's output (resumes there)")
    ap.add_argument("--config", default="cpu_small_v2")
    ap.add_argument("--jobs", type=int, default=2, help="processes for the demo files and evaluations")
    ap.add_argument("--episodes-per-layout", type=int, default=4)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    summary = retrain(args.out, args.config, args.jobs, args.episodes_per_layout)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
