"""``ovmm run``: every episode of a scenario, in local worker processes, resumable.

Episode ``k`` of the run is cell ``k // episodes`` of the (task, layout, style) grid and uses seed
``root + k``, so an episode's outcome does not depend on which worker ran it or in what order:
one worker and two workers give the same records. Finished episodes are skipped when the same
command runs again on the same run directory.

Local workers (:class:`_WorkerPool`) are spawned processes, each fed one episode at a time over
its own pipe. A worker that dies (killed, out of memory) is replaced; the episode it held is run
again once, and if its worker dies a second time it is recorded as failed
(``first_failed_stage: "worker"``, with the exit code or signal) and the run goes on. A worker that
cannot write its episode (disk full, read-only output) stops the run with an error naming the
folder; every episode finished before stays as it is. Workers report what they are doing
(``episode 7``, ``building view memory ...``, a slow placer's progress), shown on the progress bar.
"""

from __future__ import annotations

import errno
import itertools
import logging
import multiprocessing as mp
import os
import shutil
import signal
import tempfile
import time
import traceback
from collections import deque
from pathlib import Path

from tqdm import tqdm

from ovmm.episode import EpisodeSpec
from ovmm.files import file_sha256
from ovmm.metrics import summarise
from ovmm.records import (
    OutputError,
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
#: Times an episode is started before a worker death is recorded as its outcome.
MAX_ATTEMPTS = 2
#: Loggers whose INFO messages a worker forwards as its status (memory building, slow placers).
STATUS_LOGGERS = ("ovmm.stages", "moflo.mobipi")

log = logging.getLogger(__name__)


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


def dispatch_order(todo: list[EpisodeSpec]) -> list[EpisodeSpec]:
    """The first episode of every cell first, then the rest in index order.

    Workers then start on different kitchens, so they build different view memories instead of
    waiting for the same one. Records do not depend on the order (each episode has its own seed).
    """
    first, rest, seen = [], [], set()
    for spec in todo:
        cell = (spec.task, spec.layout, spec.style)
        (rest if cell in seen else first).append(spec)
        seen.add(cell)
    return first + rest


def default_run_dir(scenario: Scenario) -> Path:
    """``<output_dir>/<scenario name>``: the same command resumes the same run."""
    return Path(scenario.output_dir) / scenario.name


def _artifacts(scenario: Scenario) -> dict[str, str]:
    """``name -> "PATH sha256:HEX"`` of the weights the run loads (the shipped policy included)."""
    out = {}
    policy = getattr(scenario.policy, "resolved_checkpoint", None)
    for name, path in (("placer", getattr(scenario.placer, "checkpoint", None)),
                       ("policy", policy() if policy else None)):
        if path and Path(path).is_file():
            out[name] = f"{path} sha256:{file_sha256(path)}"
    return out


# -- worker side --------------------------------------------------------------------------------
_WORKER: dict = {}


def _worker_init(scenario_dict: dict, run_dir: str) -> None:
    import torch

    from ovmm.stages import Stages  # Stages prepares the process (ovmm.bootstrap) before any render

    # One intra-op thread in every worker: N workers then use N cores without oversubscribing, and
    # the learned stages compute the same floats whatever the worker count (same records).
    torch.set_num_threads(1)
    scenario = scenario_from_dict(scenario_dict)
    _WORKER.update(scenario=scenario, stages=Stages(scenario), run_dir=Path(run_dir))


def _worker_run(spec: EpisodeSpec) -> int:
    from ovmm.episode import run_episode

    scenario, stages, run_dir = _WORKER["scenario"], _WORKER["stages"], _WORKER["run_dir"]
    env = stages.env(spec.layout, spec.style)
    try:
        work = Path(tempfile.mkdtemp(prefix=f".work{spec.index:04d}.", dir=run_dir / "episodes"))
    except OSError as exc:
        raise _output_error(run_dir, exc) from None
    try:
        out = run_episode(scenario, spec, stages, env, work_dir=work)
        try:
            write_episode(run_dir, spec.index, out.record, out.files)
        except OSError as exc:
            raise _output_error(run_dir, exc) from None
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return spec.index


def _output_error(run_dir: Path, exc: OSError) -> OutputError:
    """Any failure to write the run directory (disk full, read-only, a file in the way) names it."""
    code = errno.errorcode.get(exc.errno, exc.errno) if exc.errno else type(exc).__name__
    return OutputError(f"cannot write episodes to {run_dir / 'episodes'}: {exc.strerror or exc} ({code}); "
                       "the run stopped, every episode finished before is kept: free space or make the "
                       "folder writable, then run the same command again to resume")


class _StatusHandler(logging.Handler):
    """Forwards a worker's status log lines to the parent."""

    def __init__(self, send):
        super().__init__(logging.INFO)
        self.send = send

    def emit(self, record):
        try:
            self.send(("status", record.getMessage()))
        except (OSError, ValueError):  # the parent is gone: nothing to tell
            pass


def _worker_main(scenario_dict: dict, run_dir: str, conn) -> None:
    """A local worker: episodes from ``conn`` one at a time until ``None``; events back on it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    handler = _StatusHandler(conn.send)
    for name in STATUS_LOGGERS:
        logging.getLogger(name).addHandler(handler)
        logging.getLogger(name).setLevel(logging.INFO)
    _worker_init(scenario_dict, run_dir)
    conn.send(("ready", os.getpid()))
    while True:
        spec = conn.recv()
        if spec is None:
            break
        conn.send(("status", f"episode {spec.index}"))
        try:
            _worker_run(spec)
        except OutputError as exc:
            conn.send(("output_error", spec.index, str(exc)))
            break
        except Exception:  # noqa: BLE001  (a bug: the parent stops the run and shows it)
            conn.send(("error", spec.index, traceback.format_exc()))
            break
        conn.send(("done", spec.index))
    _WORKER["stages"].close()


def _death_reason(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class _WorkerPool:
    """Supervised local worker processes (see the module docstring).

    Args:
        scenario: The scenario.
        run_dir: The run directory.
        workers: Worker processes.
        on_status: Called with (worker slot, status text) when a worker reports one.
        target: The worker's main function, ``(scenario_dict, run_dir, conn)``: the messages it
            sends are ``("ready", pid)``, ``("status", text)``, ``("done", index)``,
            ``("output_error", index, text)`` and ``("error", index, traceback)``.
    """

    def __init__(self, scenario: Scenario, run_dir: Path, workers: int, on_status=None, target=None):
        self.target = target or _worker_main
        self.scenario_dict = scenario.to_dict()
        self.run_dir = run_dir
        self.n = workers
        self.on_status = on_status or (lambda slot, text: None)
        self.ctx = mp.get_context("spawn")  # own GL context and MuJoCo state, never a forked copy
        self.slots: dict[int, dict] = {}
        self.attempts: dict[int, int] = {}

    def _start(self, slot: int) -> None:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=self.target, args=(self.scenario_dict, str(self.run_dir), child),
                                daemon=True, name=f"ovmm-worker-{slot}")
        proc.start()
        child.close()
        self.slots[slot] = {"proc": proc, "conn": parent, "spec": None}

    def _feed(self, slot: int, queue: deque) -> None:
        w = self.slots[slot]
        w["spec"] = queue.popleft() if queue else None
        if w["spec"] is not None:
            self.attempts[w["spec"].index] = self.attempts.get(w["spec"].index, 0) + 1
        try:
            w["conn"].send(w["spec"])
        except (BrokenPipeError, OSError):  # it died meanwhile: its sentinel tells
            pass

    def run(self, todo: list[EpisodeSpec]):
        """Yield each episode index as it finishes (as a record on disk, or recorded as failed)."""
        from multiprocessing.connection import wait

        queue = deque(todo)
        for slot in range(min(self.n, len(todo))):
            self._start(slot)
        try:
            while self.slots:
                handles = {}
                for slot, w in self.slots.items():
                    handles[w["conn"]] = slot
                    handles[w["proc"].sentinel] = slot
                for h in wait(list(handles)):
                    slot = handles[h]
                    if slot not in self.slots:
                        continue
                    yield from self._service(slot, queue)
        finally:
            for w in self.slots.values():
                if w["proc"].is_alive():
                    w["proc"].kill()
                w["proc"].join(timeout=5)
            self.slots.clear()

    def _service(self, slot: int, queue: deque):
        w = self.slots[slot]
        conn, proc = w["conn"], w["proc"]
        while True:  # every message first: a worker may finish an episode and exit right after
            try:
                if not conn.poll():
                    break
                msg = conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "ready":
                self._feed(slot, queue)
            elif kind == "status":
                self.on_status(slot, msg[1])
            elif kind == "done":
                w["spec"] = None
                yield msg[1]
                self._feed(slot, queue)
            elif kind == "output_error":
                raise OutputError(msg[2])
            elif kind == "error":
                raise RuntimeError(f"episode {msg[1]} failed in worker {slot}:\n{msg[2]}")
        proc.join(timeout=0)
        if proc.exitcode is None:  # alive: only its pipe had something
            return
        # The worker exited: at the end of its work, or it died holding an episode.
        spec = w["spec"]
        del self.slots[slot]
        if spec is None:
            return
        reason = _death_reason(proc.exitcode)
        if self.attempts.get(spec.index, 0) < MAX_ATTEMPTS:
            log.warning("worker %d (episode %d) %s; a new worker runs the episode again", slot, spec.index,
                        reason)
            queue.appendleft(spec)
        else:
            log.warning("worker %d %s on episode %d again; recorded as failed", slot, reason, spec.index)
            _record_worker_death(self.run_dir, spec, reason, self.attempts[spec.index])
            yield spec.index
        if queue:
            self._start(slot)


def _record_worker_death(run_dir: Path, spec: EpisodeSpec, reason: str, attempts: int) -> None:
    """A failed episode record for an episode whose worker died every time it ran it."""
    import io

    import numpy as np

    record = {"episode": spec.index, "seed": spec.seed, "task": spec.task, "layout": spec.layout,
              "style": spec.style, "nav_success": False, "manip_success": False,
              "retrieval_success": None, "placement_reachable": False, "first_failed_stage": "worker",
              "stages": {"error": {"status": "failed", "reason": f"the worker process {reason} "
                                                                 f"({attempts} attempts)"}},
              "worker_died": {"reason": reason, "attempts": attempts}}
    buf = io.BytesIO()
    np.savez_compressed(buf, worker_died=np.array(reason))  # nothing to replay: the episode never ended
    write_episode(run_dir, spec.index, record, {"replay.npz": buf.getvalue()})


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
    try:
        prepare_run_dir(run_dir, scenario.to_dict(), _artifacts(scenario))
        clean_partial(run_dir)
        set_damaged_aside(run_dir)  # a damaged episode is run again, its files kept in RUN/damaged/
    except OSError as exc:
        raise _output_error(run_dir, exc) from None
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
            status: dict[int, str] = {}

            def show(slot: int, text: str) -> None:
                status[slot] = text
                bar.set_postfix_str(" | ".join(f"w{k}: {v}" for k, v in sorted(status.items())), refresh=True)

            for _ in _WorkerPool(scenario, run_dir, workers, on_status=show).run(dispatch_order(todo)):
                bar.update(1)
    finally:
        bar.close()
        records = read_records(run_dir)
        write_results(run_dir, records)
        summary = summarise(records)
        summary["wall_s_this_invocation"] = time.perf_counter() - t0
        write_summary(run_dir, summary)
    return run_dir
