"""The harness's view of the four stages, built from a scenario by registry name.

Each stage package keeps its own registry (``nav.retrieval.RETRIEVERS``, ``nav.planner.PLANNERS``,
``nav.follower.FOLLOWERS``, ``moflo.PLACERS``, ``manip.POLICIES``); this module turns a scenario's
``type:`` entries into ready objects and adapts their results into plain records. Objects that
are expensive to build (view memories, models, environments) are cached per worker process.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import tempfile
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ovmm.scenario import Scenario
from ovmm.world.env import ROBOT_FOOTPRINT, OvmmKitchen, make_env
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import Task, TaskInstance, get_task

log = logging.getLogger(__name__)

#: Kitchen environments and view memories one worker keeps, the least recently used dropped
#: first. Why: a memory holds 100-250 MB of views and an environment a few hundred MB more, and
#: a scenario over many kitchens (``novel_style``: 30 memories in 10 kitchens) grew one worker
#: past 12 GB until the kernel killed it. A dropped memory reloads from the disk cache.
MAX_ENVS = 4
MAX_MEMORIES = 6


def _keep(cache: OrderedDict, key, value, limit: int, release=None):
    """Put ``value`` in the LRU ``cache``, dropping (and releasing) the oldest beyond ``limit``."""
    cache[key] = value
    cache.move_to_end(key)
    while len(cache) > limit:
        _, old = cache.popitem(last=False)
        if release is not None:
            release(old)
    return value


def cache_dir() -> Path:
    """Where view memories are cached between runs (``$OVMM_CACHE``, else the temp folder)."""
    return Path(os.environ.get("OVMM_CACHE", Path(tempfile.gettempdir()) / "ovmm_cache"))


@dataclass
class NavOutcome:
    """Navigation to the query pose."""

    status: str
    record: dict
    instruction: str
    query_pose: BasePose | None = None
    path: tuple[BasePose, ...] = ()
    view_rgb: np.ndarray | None = None
    score: float = 0.0


@dataclass
class PlaceOutcome:
    """The placer's decision."""

    status: str
    record: dict
    pose: BasePose | None = None


@dataclass
class DriveOutcome:
    """Planning and following a path to a pose."""

    status: str
    plan_record: dict
    follow_record: dict
    path: tuple[BasePose, ...] = ()


def _pose(p: BasePose | None):
    return None if p is None else p.to_dict()


@dataclass
class Stages:
    """Ready stage objects for one scenario in one worker process."""

    scenario: Scenario
    _envs: OrderedDict = field(default_factory=OrderedDict)
    _memories: OrderedDict = field(default_factory=OrderedDict)
    _planners: dict = field(default_factory=dict)
    _placers: dict = field(default_factory=dict)
    _policy: object = None
    _retriever: object = None

    def __post_init__(self):
        from nav.follower import make_follower
        from ovmm.bootstrap import prepare_process

        prepare_process()  # the text stack before this process's first render

        self.follower = make_follower(self.scenario.follower)

    # -- shared objects ---------------------------------------------------------------------------
    def env(self, layout: int, style: int) -> OvmmKitchen:
        """This worker's environment for a kitchen."""
        key = (layout, style)
        if key in self._envs:
            self._envs.move_to_end(key)
            return self._envs[key]
        return _keep(self._envs, key, make_env(layout, style), MAX_ENVS, release=lambda env: env.close())

    def close(self) -> None:
        """Release environments."""
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def occupancy(self, kitchen, inst: TaskInstance):
        """The kitchen's occupancy with the instance's drawers and doors standing open."""
        return kitchen.occupancy_with_open(dict(inst.initial_joints))

    def goal_clearance_m(self, kitchen, inst: TaskInstance) -> float:
        """Clearance at which a pose is sure to pass the planner's own (conservative) check.

        Memory tours and placers use it so that the poses they hand over are plannable goals.
        """
        planner = self.planner(kitchen, inst)
        return self.scenario.planner.clearance_m + planner.safety_margin_m

    def planner(self, kitchen, inst: TaskInstance):
        """The configured planner for a kitchen in an instance's fixture state (set up once)."""
        from nav.planner import make_planner

        key = (kitchen.layout_id, kitchen.style_id, inst.initial_joints)
        if key not in self._planners:
            if len(self._planners) > 32:  # instances rarely repeat: keep the cache small
                self._planners.clear()
            self._planners[key] = make_planner(self.scenario.planner, self.occupancy(kitchen, inst),
                                               ROBOT_FOOTPRINT, seed=self.scenario.seed)
        return self._planners[key]

    def memory(self, env: OvmmKitchen, task: Task, inst: TaskInstance):
        """The view memory of this kitchen with this instance's fixtures open (disk-cached).

        A memory is gathered once per (layout, style, task, which fixtures stand open): the tour
        sees the same fixtures open as the episode does, and instances that differ only in their
        target share one (the disambiguation tasks open every drawer whichever is named). It is
        built from the first sample seed with that scene (:func:`_seed_for_scene`), so which
        episode asks first never changes it.
        """
        from nav.memory import ViewMemory, build_memory, tour_tag

        nav = self.scenario.navigator
        k = env.kitchen
        scene = _open_fixtures(inst)
        key = (k.layout_id, k.style_id, task.name, scene, nav.memory_spacing_m, nav.memory_headings,
               nav.memory_arm, nav.memory_antialias)
        if key in self._memories:
            self._memories.move_to_end(key)
            return self._memories[key]
        clearance_m = self.goal_clearance_m(k, inst)
        seed = _seed_for_scene(task, scene)
        tour = tour_tag(nav.memory_arm, nav.memory_antialias)
        folder = cache_dir() / "memory" / (f"l{k.layout_id}_s{k.style_id}_{task.name}_seed{seed}_"
                                           f"{nav.memory_spacing_m:g}m_{nav.memory_headings}h_"
                                           f"{clearance_m:.3f}c_{tour}")
        with _exclusive(cache_dir() / "locks" / f"memory_{folder.name}.lock",
                        f"waiting for the view memory of layout {k.layout_id} (another worker builds it)"):
            try:
                memory = ViewMemory.load(folder)
            except (FileNotFoundError, ValueError):
                state = env.get_state()
                log.info("building view memory: layout %d style %d, %s (%s open)", k.layout_id, k.style_id,
                         task.name, ", ".join(scene) or "nothing")
                t0 = time.perf_counter()
                memory = build_memory(k.layout_id, k.style_id, task=task.name, seed=seed,
                                      spacing_m=nav.memory_spacing_m, n_headings=nav.memory_headings,
                                      clearance_m=clearance_m, progress=False, env=env, arm=nav.memory_arm,
                                      antialias=nav.memory_antialias)
                memory.save(folder)
                env.set_state(state)
                log.info("view memory of layout %d built: %d views in %.0f s", k.layout_id, len(memory),
                         time.perf_counter() - t0)
            if self.retriever().prepare_memory(memory):  # e.g. the learned backend's view embeddings
                memory.save_embeddings(folder)
        return _keep(self._memories, key, memory, MAX_MEMORIES)

    def retriever(self):
        """The configured retrieval backend, built by its class from the navigator section."""
        from nav.retrieval import retriever_class

        if self._retriever is None:
            nav = self.scenario.navigator
            self._retriever = retriever_class(nav.type).from_navigator(nav)
        return self._retriever

    # -- stages ---------------------------------------------------------------------------------
    def navigate(self, env, task: Task, inst: TaskInstance, start: BasePose) -> NavOutcome:
        """Retrieve a view for the full instruction and drive to its pose."""
        nav = self.scenario.navigator
        if nav.type == "none":
            return NavOutcome("ok", {"status": "ok", "type": "none", "query_pose": start.to_dict()},
                              inst.instruction, query_pose=start)
        state = env.get_state()
        memory = self.memory(env._env if hasattr(env, "_env") else env, task, inst)
        env.set_state(state)
        result = self.retriever().retrieve(memory, inst.full_instruction)
        record = {"type": nav.type, "view_index": result.view_index, "score": result.score,
                  "query_pose": result.pose.to_dict(), "parsed_instruction": result.instruction,
                  "ranking": [list(r) for r in result.ranking]}
        drive = self.drive(env, start, result.pose, inst)
        record.update({"status": "ok" if drive.status == "ok" else "failed",
                       "reason": drive.follow_record.get("reason") or drive.plan_record.get("reason", ""),
                       "plan": drive.plan_record, "follow": drive.follow_record})
        return NavOutcome(record["status"], record, result.instruction, query_pose=result.pose,
                          path=drive.path, view_rgb=memory.frame(result.view_index).rgb,
                          score=result.score)

    def drive(self, env, start: BasePose, goal: BasePose, inst: TaskInstance) -> DriveOutcome:
        """Plan a collision-free base path and follow it (or teleport)."""
        plan = self.planner(env.kitchen, inst).plan(start, goal)
        plan_record = {"status": str(plan.status.value), "reason": plan.reason,
                       "planning_time_s": plan.planning_time_s, "length_m": plan.length_m,
                       "goal": goal.to_dict()}
        if str(plan.status.value) != "exact":
            return DriveOutcome("failed", plan_record, {"status": "skipped", "reason": "no exact plan"})
        result = self.follower.follow(env, plan.path)
        follow_record = {"status": str(result.status.value), "mode": result.mode,
                         "reached_pose": result.reached_pose.to_dict(),
                         "position_error_m": result.position_error_m,
                         "heading_error_rad": result.heading_error_rad, "sim_time_s": result.sim_time_s,
                         "steps": result.steps, "path_length_m": result.path_length_m,
                         "contacts": [list(c) for c in result.contacts],
                         "contact_steps": result.contact_steps,
                         "reason": "" if str(result.status.value) == "reached"
                         else f"follower {result.status.value}"}
        status = "ok" if str(result.status.value) == "reached" else "failed"
        return DriveOutcome(status, plan_record, follow_record, path=tuple(plan.path))

    def place(self, frame, instruction: str, current: BasePose, task: Task, inst: TaskInstance,
              episode_seed: int | None = None, site_xy_m: tuple[float, float] | None = None,
              env=None) -> PlaceOutcome:
        """Ask the configured placer for a base pose (``env``: the simulator its views render from)."""
        from moflo.placer import PlacementContext, make_placer
        from ovmm.world.views import SceneViews

        settings = self.scenario.placer
        kwargs = settings.placer_kwargs(task.name)  # the checkpoint resolved for the task
        checkpoint = kwargs.get("checkpoint")
        if checkpoint not in self._placers:
            self._placers[checkpoint] = make_placer(settings.type, seed=self.scenario.seed, **kwargs)
        placer = self._placers[checkpoint]
        footprint = ROBOT_FOOTPRINT.inflated(self.goal_clearance_m(task.kitchen, inst))
        ctx = PlacementContext(kitchen=task.kitchen, task_name=task.name, target_fixture=inst.target,
                               target_role=inst.target_role, occupancy=self.occupancy(task.kitchen, inst),
                               footprint=footprint, episode_seed=episode_seed, site_xy_m=site_xy_m,
                               views=None if env is None else SceneViews(env), scene_id=scene_id(task, inst))
        placement = placer.place(frame, instruction, current, ctx)
        oracle = task.oracle_pose(task.target_fixture(inst), inst.target_role)
        d_m, d_rad = placement.pose.distance_to(oracle)
        record = {"status": "ok", "type": self.scenario.placer.type, "instruction": instruction,
                  "current_pose": current.to_dict(), "predicted_pose": placement.pose.to_dict(),
                  "oracle_pose": oracle.to_dict(), "position_error_m": d_m, "heading_error_rad": d_rad,
                  "checkpoint": checkpoint, "timings_ms": dict(placement.timings_ms),
                  "n_samples": 0 if placement.samples_xyh is None else int(len(placement.samples_xyh)),
                  "info": _jsonable(placement.info)}
        return PlaceOutcome("ok", record, pose=placement.pose)

    def manipulate(self, env, task: Task, inst: TaskInstance) -> dict:
        """Run the fixed policy under the parsed instruction (:func:`manip.loop.roll_out`'s rule)."""
        from manip.loop import roll_out
        from manip.policies import policy_class

        if self._policy is None:
            self._policy = policy_class(self.scenario.policy.type).from_scenario(self.scenario.policy)
        self._policy.reset(env, task, inst)
        result = roll_out(env, task, inst, self._policy, task.horizon_steps)
        record = {"status": "ok", "type": self.scenario.policy.type, "success": result.success,
                  "conditions": result.outcome.conditions, "stopped": result.stopped,
                  "steps": result.steps, "horizon_steps": task.horizon_steps,
                  "instruction": inst.instruction}
        grounded = getattr(self._policy, "grounded_instruction", None)
        if grounded is not None:  # what the policy acted under (manip.bc.language)
            record["policy_instruction"] = grounded
            record["policy_instruction_similarity"] = self._policy.grounding_similarity
        return record

    def recording(self, work_dir: Path, spec):
        """A rerun recording for one episode, written inside ``work_dir``."""
        from ovmm.viz import EpisodeRecording

        return EpisodeRecording(work_dir / f"episode_{spec.index:04d}.rrd", f"episode_{spec.index:04d}")


@contextlib.contextmanager
def _exclusive(lock_path: Path, waiting_message: str):
    """Hold an exclusive lock on ``lock_path`` (workers building the same memory take turns)."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info(waiting_message)
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def manipulation_site(task: Task, inst: TaskInstance) -> str:
    """MJCF site the instance's manipulation acts on (handle, button, knob or lever)."""
    fixture = task.target_fixture(inst)
    roles = [r for r, _ in fixture.sites]
    role = inst.target_role if inst.target_role in roles else ("handle" if "handle" in roles else roles[0])
    return fixture.site(role)


def _jsonable(value):
    """Numbers, strings, lists and dicts only (placer reports go into record.json)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, BasePose):
        return value.to_dict()
    return value if isinstance(value, str | int | float | bool | type(None)) else repr(value)


def scene_id(task: Task, inst: TaskInstance) -> str:
    """Names an instance's scene: kitchen and the joints it opens, not which target is named."""
    k = task.kitchen
    return f"l{k.layout_id}_s{k.style_id}:" + "+".join(_open_fixtures(inst))


def _open_fixtures(inst: TaskInstance) -> tuple[str, ...]:
    """The joints an instance opens (its start state up to how far each is open)."""
    return tuple(sorted(joint for joint, _ in inst.initial_joints))


def _seed_for_scene(task: Task, scene: tuple[str, ...]) -> int:
    """The first sample seed whose instance opens the joints ``scene`` (memories are keyed by it)."""
    for seed in range(1000):
        if _open_fixtures(task.sample(np.random.default_rng(seed))) == scene:
            return seed
    raise ValueError(f"no seed below 1000 opens {list(scene)} for task {task.name!r}")


__all__ = ["Stages", "cache_dir", "get_task"]
