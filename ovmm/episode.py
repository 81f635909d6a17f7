"""One OVMM episode: navigate, capture, place, drive, manipulate; every stage recorded.

The loop (see ``docs/architecture.md``): reset the kitchen from the episode seed, start the robot at
a sampled collision-free pose, retrieve a view from the navigator's memory and drive there (planner
+ follower), capture the ego frame, let the placer predict a pose, drive there, judge navigation
success, run the policy under the parsed instruction for the task's horizon and judge
manipulation success (the task's predicate).

The record keeps four outcomes apart: ``retrieval_success`` (the view the navigator brought the
robot to shows the named target; None without a navigator), ``placement_reachable`` (an exact
plan to the placer's pose exists), ``nav_success`` (the placer's pose was reached and the named
target is visible from it: a pose the robot cannot reach is never a navigation success) and
``manip_success``. For a pose that was not reached, ``stages.nav.counterfactual_at_predicted_pose``
says whether the target would have been visible from it (rendered there, state restored).

Every call that changes the simulator goes through :class:`RecordingEnv`, so an episode is fully
described by its initial state and the logged events, and :mod:`ovmm.replay` can re-simulate it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from ovmm.scenario import Scenario
from ovmm.world.camera import MIN_VISIBLE_PIXEL_SHARE, EgoFrame, is_visible
from ovmm.world.env import ROBOT_FOOTPRINT, OvmmKitchen
from ovmm.world.geometry import BasePose, wrap_angle
from ovmm.world.tasks import Task, TaskInstance, get_task, resolve_target

_START_TRIES = 200


@dataclass(frozen=True)
class EpisodeSpec:
    """Which episode: its index in the run and the cell it belongs to."""

    index: int
    seed: int
    task: str
    layout: int
    style: int


@dataclass
class EventLog:
    """Everything done to the simulator after the initial state, in order.

    ``kinds[i]`` is 0 for a control step (``values[i]`` the 10-dim action) and 1 for a teleport
    (``values[i][:3]`` the pose).
    """

    kinds: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(kinds, values) as arrays."""
        vals = np.stack(self.values) if self.values else np.zeros((0, 10))
        return np.asarray(self.kinds, dtype=np.int8), vals


class RecordingEnv:
    """Pass-through to an :class:`OvmmKitchen` that logs steps and teleports and times MuJoCo."""

    STEP, TELEPORT = 0, 1

    def __init__(self, env: OvmmKitchen):
        self._env = env
        self.log = EventLog()
        self.sim_wall_s = 0.0  # wall time inside stepping and rendering
        self.trajectory: list[BasePose] = []
        self.marks: dict[str, int] = {}  # event counts at named points (e.g. before placement)
        self.digests: list[int] = []  # state digest after each event, to locate a replay divergence
        self._bad_qacc = int(env.mj_data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, action) -> None:
        """Step and log the action."""
        a = np.asarray(action, dtype=np.float64).copy()
        t = time.perf_counter()
        self._env.step(a)
        self.sim_wall_s += time.perf_counter() - t
        d = self._env.mj_data
        bad = int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        if bad != self._bad_qacc or not np.isfinite(d.qpos).all():
            self._bad_qacc = bad
            raise SimulationError(f"simulation unstable at step {len(self.log.kinds)} (MuJoCo reset "
                                  "the state after a bad acceleration)")
        self.log.kinds.append(self.STEP)
        self.log.values.append(a)
        self.digests.append(state_digest(self._env))
        if len(self.log.kinds) % 5 == 0:
            self.trajectory.append(self._env.base_pose())

    def set_base_pose(self, pose: BasePose) -> None:
        """Teleport and log it."""
        self._env.set_base_pose(pose)
        v = np.zeros(10)
        v[:3] = pose.as_array()
        self.log.kinds.append(self.TELEPORT)
        self.log.values.append(v)
        self.digests.append(state_digest(self._env))
        self.trajectory.append(pose)

    def render_ego(self) -> EgoFrame:
        """Render (timed; rendering never changes the state)."""
        t = time.perf_counter()
        frame = self._env.render_ego()
        self.sim_wall_s += time.perf_counter() - t
        return frame


def state_digest(env: OvmmKitchen) -> int:
    """64-bit digest of the positions and velocities (cheap enough to take every step)."""
    import hashlib

    d = env.mj_data
    h = hashlib.blake2b(d.qpos.tobytes(), digest_size=8)
    h.update(d.qvel.tobytes())
    return int.from_bytes(h.digest(), "little", signed=True)


def apply_events(env: OvmmKitchen, kinds: np.ndarray, values: np.ndarray,
                 digests: np.ndarray | None = None) -> int | None:
    """Re-apply logged events; returns the first event whose state digest differs, or None."""
    for i, (kind, value) in enumerate(zip(kinds, values, strict=True)):
        if kind == RecordingEnv.STEP:
            env.step(value)
        else:
            env.set_base_pose(BasePose(float(value[0]), float(value[1]), float(value[2])))
        if digests is not None and state_digest(env) != int(digests[i]):
            return i
    return None


def sample_instance(scenario: Scenario, spec: EpisodeSpec, task: Task,
                    rng: np.random.Generator) -> TaskInstance:
    """The episode's task instance: drawn from the task's pool, or with a user's instruction.

    With ``scenario.instructions``, the cell's episodes take them in turn (episode ``e`` of the cell
    the ``e mod n``-th): the text is what the robot is told (``pool`` ``"user"``), the target is
    resolved for the layout (:func:`~ovmm.world.tasks.resolve_target`) and success is judged
    against it; the fixtures' start states are drawn as usual.
    """
    if not scenario.instructions:
        return task.sample(rng, scenario.instruction_pool)
    user = scenario.instructions[(spec.index % scenario.episodes) % len(scenario.instructions)]
    inst = task.sample(rng, scenario.instruction_pool, target=resolve_target(task, user.target))
    return replace(inst, instruction=user.text, full_instruction=user.text, pool="user",
                               paraphrase_index=-1)


def sample_start_pose(scenario: Scenario, task: Task, inst: TaskInstance, rng: np.random.Generator,
                      clearance_m: float) -> BasePose:
    """A start pose from the scenario's start distribution whose footprint, grown by ``clearance_m``, is free.

    Episodes pass the planner's clearance plus its safety margin
    (:meth:`ovmm.stages.Stages.goal_clearance_m`), so the planner accepts every start they draw.
    """
    kitchen = task.kitchen
    occ = kitchen.occupancy_with_open(dict(inst.initial_joints))
    cfg = scenario.start
    if cfg.type == "view_pose":
        centre = task.start_view_pose(inst)
        for _ in range(_START_TRIES):
            dx, dy = rng.uniform(-cfg.jitter_m, cfg.jitter_m, 2)
            dh = rng.uniform(-cfg.jitter_rad, cfg.jitter_rad)
            pose = BasePose(centre.x_m + dx, centre.y_m + dy, wrap_angle(centre.heading_rad + dh))
            if not occ.footprint_collides(pose, ROBOT_FOOTPRINT, clearance_m):
                return pose
    else:
        x0, x1, y0, y1 = kitchen.bounds_m
        for _ in range(_START_TRIES * 10):
            pose = BasePose(rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-math.pi, math.pi))
            if not occ.footprint_collides(pose, ROBOT_FOOTPRINT, clearance_m):
                return pose
    raise RuntimeError(f"no collision-free start pose found for {inst.task} in layout "
                       f"{kitchen.layout_id} ({cfg.type}, jitter {cfg.jitter_m} m)")


@dataclass
class EpisodeOutput:
    """What an episode hands back to the runner: its record and the files to store beside it."""

    record: dict
    files: dict[str, bytes | Path]


@dataclass
class _Episode:
    """Mutable state of one episode while it runs."""

    scenario: Scenario
    stages: object
    renv: RecordingEnv
    task: Task
    inst: TaskInstance
    rec: dict
    initial_state: np.ndarray
    t_start: float
    t_start_unix_s: float = 0.0
    viz: object = None
    frame_query: EgoFrame | None = None
    state_before_place: np.ndarray | None = None
    nav_success: bool = False
    manip_success: bool = False
    first_failed: str | None = None


def run_episode(scenario: Scenario, spec: EpisodeSpec, stages, env: OvmmKitchen,
                work_dir: Path | None = None) -> EpisodeOutput:
    """Run one episode with ready-built ``stages`` (:class:`ovmm.stages.Stages`) in ``env``."""
    t_start, t_start_unix_s = time.perf_counter(), time.time()
    rng = np.random.default_rng(spec.seed)
    env.reset()
    task = get_task(spec.task, env.kitchen)
    inst = sample_instance(scenario, spec, task, rng)
    task.apply(env, inst)
    # Clear by the planner's margin too: a start the planner's own check refuses fails every placer.
    start = sample_start_pose(scenario, task, inst, rng, stages.goal_clearance_m(env.kitchen, inst))
    env.set_base_pose(start)
    rec = {"episode": spec.index, "seed": spec.seed, "task": spec.task, "layout": spec.layout,
           "style": spec.style, "target": inst.target, "instruction": inst.full_instruction,
           "instance": inst.to_dict(), "start_pose": start.to_dict(),
           "placer": scenario.placer.type, "follower_mode": scenario.follower.type, "stages": {}}
    ep = _Episode(scenario, stages, RecordingEnv(env), task, inst, rec, env.get_state(), t_start,
                  t_start_unix_s)
    if scenario.record.rerun and work_dir is not None:
        ep.viz = stages.recording(work_dir, spec)
    try:
        t = time.perf_counter()
        nav = stages.navigate(ep.renv, task, inst, start)
        rec["stages"]["nav"] = {**nav.record, "time_s": time.perf_counter() - t}
        if ep.viz:
            ep.viz.at(0)
            ep.viz.pose("start", start)
            if nav.query_pose is not None:
                ep.viz.pose("query", nav.query_pose)
            if nav.view_rgb is not None:
                ep.viz.memory_view(nav.view_rgb, nav.query_pose, nav.score)
            ep.viz.base_path("to_query", nav.path)
        if nav.status != "ok":
            ep.first_failed = "nav"
            return _finish(ep)
        ep.frame_query = ep.renv.render_ego()
        ep.state_before_place = env.get_state()
        ep.renv.marks["before_place"] = len(ep.renv.log.kinds)
        return continue_from_capture(ep, nav.instruction)
    except SimulationError as exc:
        rec["stages"]["error"] = {"status": "failed", "reason": str(exc)}
        ep.first_failed = ep.first_failed or "sim"
        return _finish(ep)


def continue_from_capture(ep: _Episode, instruction: str) -> EpisodeOutput:
    """Placement, driving and manipulation from the captured ego frame (replay re-enters here)."""
    stages, renv, task, inst, rec = ep.stages, ep.renv, ep.task, ep.inst, ep.rec
    target = task.target_fixture(inst)
    try:
        query_reached = renv.base_pose()
        if ep.frame_query is not None and rec["stages"].get("nav", {}).get("type") not in (None, "none"):
            # The navigator's part alone: does the view it brought the robot to show the target?
            rec["retrieval_success"] = is_visible(inst.target, ep.frame_query)
        from ovmm.stages import manipulation_site

        site = renv.site_xpos(manipulation_site(task, inst))
        looks = ep.scenario.placement.looks
        frame, at = ep.frame_query, query_reached
        for look in range(looks):
            t = time.perf_counter()
            placement = stages.place(frame, instruction, at, task, inst, episode_seed=rec["seed"],
                                     site_xy_m=(float(site[0]), float(site[1])), env=renv)
            rec["stages"]["place"] = {**placement.record, "time_s": time.perf_counter() - t}
            if ep.viz:
                ep.viz.at(len(renv.log.kinds))
                ep.viz.ego("query" if look == 0 else f"look_{look + 1}", frame)
                if placement.pose is not None:
                    ep.viz.pose("predicted" if look == looks - 1 else f"predicted_look_{look + 1}",
                                placement.pose)
                ep.viz.pose("oracle", task.oracle_pose(target, inst.target_role))
            if placement.status != "ok":
                ep.first_failed = "place"
                return _finish(ep)
            t = time.perf_counter()
            drive = stages.drive(renv, at, placement.pose, inst)
            rec["stages"]["plan"] = dict(drive.plan_record)
            rec["stages"]["follow"] = {**drive.follow_record, "time_s": time.perf_counter() - t}
            if ep.viz:
                ep.viz.base_path("to_target" if look == looks - 1 else f"to_look_{look + 2}", drive.path)
            if look == looks - 1 or drive.status != "ok":
                break
            # Look again from where the robot now stands: the next decision sees this frame.
            rec["stages"].setdefault("earlier_looks", []).append(
                {k: rec["stages"].pop(k) for k in ("place", "plan", "follow")})
            frame, at = renv.render_ego(), renv.base_pose()
        renv.marks["after_drive"] = len(renv.log.kinds)
        frame_final = renv.render_ego()
        visible_reached = is_visible(inst.target, frame_final)
        reachable = drive.plan_record["status"] == "exact"
        reached = drive.status == "ok"
        # Navigation succeeds at the placer's pose: reached, and the named target seen from there.
        ep.nav_success = reachable and reached and visible_reached
        nav_rec = rec["stages"].setdefault("nav", {})
        nav_rec["target_visible_at_reached_pose"] = visible_reached
        nav_rec["target_pixel_share"] = frame_final.pixel_share(inst.target)
        rec["placement_reachable"] = reachable
        if not reached:
            # Counterfactual, labelled: what the placer's pose would have shown, state restored.
            share = pixel_share_at(renv, placement.pose, inst.target)
            nav_rec["counterfactual_at_predicted_pose"] = {
                "target_visible": share >= MIN_VISIBLE_PIXEL_SHARE, "target_pixel_share": share,
                "note": "rendered at the predicted pose without moving the robot there"}
        if ep.viz:
            ep.viz.at(len(renv.log.kinds))
            ep.viz.ego("reached", frame_final)
        if not reached:
            ep.first_failed = "plan" if not reachable else "follow"
            return _finish(ep)
        if not ep.nav_success:
            ep.first_failed = "nav"
        t = time.perf_counter()
        manip = stages.manipulate(renv, task, inst)
        rec["stages"]["manip"] = {**manip, "time_s": time.perf_counter() - t}
        ep.manip_success = bool(manip["success"])
        if not ep.manip_success and ep.first_failed is None:
            ep.first_failed = "manip"
        return _finish(ep)
    except SimulationError as exc:
        rec["stages"]["error"] = {"status": "failed", "reason": str(exc)}
        ep.first_failed = ep.first_failed or "sim"
        return _finish(ep)


def pixel_share_at(renv: RecordingEnv, pose: BasePose, fixture_name: str) -> float:
    """Pixel share of a fixture in the ego view from ``pose``, leaving the simulator as it was.

    Rendered on the wrapped environment (:meth:`~ovmm.world.env.OvmmKitchen.render_ego_at`), so
    it is not an event of the episode and the state is restored exactly.
    """
    return renv._env.render_ego_at([pose])[0].pixel_share(fixture_name)


class SimulationError(RuntimeError):
    """The simulator became unstable (non-finite state); the episode ends as failed."""


def _finish(ep: _Episode) -> EpisodeOutput:
    renv, rec = ep.renv, ep.rec
    final_state = renv.get_state()
    rec.update({
        "retrieval_success": rec.get("retrieval_success"),
        "placement_reachable": rec.get("placement_reachable", False),
        "nav_success": bool(ep.nav_success), "manip_success": bool(ep.manip_success),
        "first_failed_stage": ep.first_failed, "final_pose": renv.base_pose().to_dict(),
        "steps": int(sum(1 for k in renv.log.kinds if k == RecordingEnv.STEP)),
        "wall_s": time.perf_counter() - ep.t_start, "sim_s": renv.sim_wall_s,
        # Unix times let a run's throughput be measured apart from worker start-up.
        "started_unix_s": ep.t_start_unix_s, "finished_unix_s": time.time(),
        "final_state_sha1": _digest(final_state),
    })
    kinds, values = renv.log.arrays()
    arrays = {"initial_state": ep.initial_state, "event_kinds": kinds, "event_values": values,
              "event_digests": np.array(renv.digests, dtype=np.int64), "final_state": final_state,
              "marks": np.array([renv.marks.get("before_place", -1), renv.marks.get("after_drive", -1)])}
    if ep.state_before_place is not None:
        arrays["state_before_place"] = ep.state_before_place
    files: dict[str, bytes | Path] = {"replay.npz": _npz(arrays)}
    f = ep.frame_query
    if f is not None:
        files["ego_query.npz"] = _npz({"rgb": f.rgb, "depth_m": f.depth_m, "segmentation": f.segmentation,
                                       "K": f.K, "T_world_camera": f.T_world_camera,
                                       "base_pose": f.base_pose.as_array(),
                                       "fixture_names": np.array(f.fixture_names)})
    if ep.viz is not None:
        ep.viz.at(len(renv.log.kinds))
        ep.viz.trajectory(renv.trajectory)
        ep.viz.outcome(f"nav {'success' if ep.nav_success else 'failure'}, manip "
                       f"{'success' if ep.manip_success else 'failure'}; first failed: {ep.first_failed}")
        ep.viz.close()
        files["episode.rrd"] = ep.viz.file
    return EpisodeOutput(record=rec, files=files)


def _digest(state: np.ndarray) -> str:
    import hashlib

    return hashlib.sha1(np.ascontiguousarray(state, dtype=np.float64).tobytes()).hexdigest()


def _npz(arrays: dict) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()
