"""``ovmm run``: every episode of a scenario, in local worker processes, resumable.

Episode ``k`` of the run is cell ``k // episodes`` of the (task, layout, style) grid and uses seed
``root + k``, so an episode's outcome does not depend on which worker ran it or in what order:
one worker and two workers give the same records. Finished episodes are skipped when the same
command runs again on the same run directory.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from ovmm.episode import EpisodeSpec
from ovmm.files import file_sha256
from ovmm.metrics import summarise
from ovmm.records import (
    clean_partial,
    finished_episodes,
    prepare_run_dir,
    read_records,
    set_damaged_aside,
    write_episode,
    write_results,
    write_summary,
)
from ovmm.scenario import Scenario, scenario_from_dict

EXECUTORS = ("local", "ray")


def episode_specs(scenario: Scenario) -> list[EpisodeSpec]:
    """All episodes of a scenario, in index order."""
    specs = []
    cells = itertools.product(scenario.tasks, scenario.layouts, scenario.styles)
    for c, (task, layout, style) in enumerate(cells):
        for e in range(scenario.episodes):
            k = c * scenario.episodes + e
            specs.append(EpisodeSpec(index=k, seed=scenario.seed + k, task=task, layout=layout,
                                     style=style))
    return specs


def default_run_dir(scenario: Scenario) -> Path:
    """``<output_dir>/<scenario name>``: the same command resumes the same run."""
    return Path(scenario.output_dir) / scenario.name


def _artifacts(scenario: Scenario) -> dict[str, str]:
    out = {}
    for name, path in (("placer", getattr(scenario.placer, "checkpoint", None)),
                       ("policy", scenario.policy.checkpoint)):
        if path and Path(path).is_file():
            out[name] = f"{path} sha256:{file_sha256(path)}"
    return out


# -- worker side --------------------------------------------------------------------------------
_WORKER: dict = {}


def _worker_init(scenario_dict: dict, run_dir: str) -> None:
    import torch

    import ovmm  # noqa: F401  (MUJOCO_GL before mujoco in a fresh process)
    from ovmm.stages import Stages

    # One intra-op thread in every worker: N workers then use N cores without oversubscribing, and
    # the learned stages compute the same floats whatever the worker count (same records).
    torch.set_num_threads(1)
    scenario = scenario_from_dict(scenario_dict)
    _WORKER.update(scenario=scenario, stages=Stages(scenario), run_dir=Path(run_dir))


def _worker_run(spec: EpisodeSpec) -> int:
    from ovmm.episode import run_episode

    scenario, stages, run_dir = _WORKER["scenario"], _WORKER["stages"], _WORKER["run_dir"]
    env = stages.env(spec.layout, spec.style)
    work = Path(tempfile.mkdtemp(prefix=f".work{spec.index:04d}.", dir=run_dir / "episodes"))
    try:
        out = run_episode(scenario, spec, stages, env, work_dir=work)
        write_episode(run_dir, spec.index, out.record, out.files)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return spec.index


def _run_on_ray(scenario: Scenario, run_dir: Path, todo: list[EpisodeSpec], workers: int):
    """Run episodes on Ray actors (a local instance unless ``RAY_ADDRESS`` names a cluster).

    Each actor is one worker process with its own environments; the run directory must be on a
    file system every node shares. Yields episode indices as they finish.
    """
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=None if "RAY_ADDRESS" in os.environ else workers,
                 include_dashboard=False, log_to_driver=False)
    try:
        @ray.remote(num_cpus=1)
        class EpisodeWorker:
            def __init__(self, scenario_dict, run_dir_str):
                _worker_init(scenario_dict, run_dir_str)

            def run(self, spec):
                return _worker_run(spec)

        actors = [EpisodeWorker.remote(scenario.to_dict(), str(run_dir)) for _ in range(workers)]
        pool = ray.util.ActorPool(actors)
        yield from pool.map_unordered(lambda actor, spec: actor.run.remote(spec), todo)
    finally:
        if started:
            ray.shutdown()


def run_scenario(scenario: Scenario, run_dir: Path | None = None, workers: int = 1,
                 executor: str = "local", progress: bool = True) -> Path:
    """Run (or resume) every episode of ``scenario``; returns the run directory."""
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; valid executors: {list(EXECUTORS)}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(scenario)
    prepare_run_dir(run_dir, scenario.to_dict(), _artifacts(scenario))
    clean_partial(run_dir)
    set_damaged_aside(run_dir)  # a damaged episode is run again, its files kept in RUN/damaged/
    done = finished_episodes(run_dir)
    todo = [s for s in episode_specs(scenario) if s.index not in done]
    bar = tqdm(total=len(todo) + len(done), initial=len(done), disable=not progress,
               desc=scenario.name, unit="ep")
    t0 = time.perf_counter()
    try:
        if todo and workers == 1:
            import torch

            threads = torch.get_num_threads()
            _worker_init(scenario.to_dict(), str(run_dir))
            try:
                for spec in todo:
                    _worker_run(spec)
                    bar.update(1)
            finally:
                _WORKER["stages"].close()
                _WORKER.clear()
                torch.set_num_threads(threads)  # the caller's process gets its setting back
        elif todo and executor == "ray":
            for _ in _run_on_ray(scenario, run_dir, todo, workers):
                bar.update(1)
        elif todo:
            # spawn: each worker gets its own GL context and MuJoCo state, never a forked copy.
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init,
                          initargs=(scenario.to_dict(), str(run_dir))) as pool:
                for _ in pool.imap_unordered(_worker_run, todo):
                    bar.update(1)
    finally:
        bar.close()
        records = read_records(run_dir)
        write_results(run_dir, records)
        summary = summarise(records)
        summary["wall_s_this_invocation"] = time.perf_counter() - t0
        write_summary(run_dir, summary)
    return run_dir
