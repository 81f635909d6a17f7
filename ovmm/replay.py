"""``ovmm replay``: re-simulate a recorded episode exactly, or re-run it from its placement.

Without overrides, the episode's initial state is restored and every logged step and teleport is
applied again; the state digest after each event, the final state and the outcome must match the
record, and the first divergent event is reported if they do not.

With overrides (``--set placer.type=n2m``), the simulator is restored to the state right before
placement and the recorded ego frame is handed to the new stage, so two placers (or policies) are
compared on exactly the same situation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ovmm.records import read_episode, read_scenario_json
from ovmm.scenario import ScenarioError, apply_overrides, scenario_from_dict
from ovmm.world.camera import EgoFrame, is_visible
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import TaskInstance, get_task


@dataclass(frozen=True)
class ReplayReport:
    """What a replay found."""

    identical: bool
    divergent_event: int | None
    final_state_equal: bool
    outcome_equal: bool
    recorded: dict
    replayed: dict

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {"identical": self.identical, "divergent_event": self.divergent_event,
                "final_state_equal": self.final_state_equal, "outcome_equal": self.outcome_equal,
                "recorded": self.recorded, "replayed": self.replayed}


def _load(episode_dir: Path):
    episode_dir = Path(episode_dir)
    record_path = episode_dir / "record.json"
    if not record_path.is_file():
        raise FileNotFoundError(f"{episode_dir}: not a finished episode (no record.json)")
    run_dir = episode_dir.parent.parent
    scenario_path = run_dir / "scenario.json"
    if not scenario_path.is_file():
        raise FileNotFoundError(f"{run_dir}: no scenario.json; is {episode_dir} inside a run directory?")
    record = read_episode(episode_dir)  # a damaged one is refused, naming what is wrong
    if "worker_died" in record:
        raise ValueError(f"{episode_dir}: recorded as failed because its worker process "
                         f"{record['worker_died']['reason']} every time it ran it; nothing to replay")
    scenario_dict = read_scenario_json(run_dir)
    arrays = dict(np.load(episode_dir / "replay.npz"))
    return record, scenario_dict, arrays


def _instance(record: dict) -> TaskInstance:
    return TaskInstance.from_dict(record["instance"])


def replay_exact(episode_dir: str | Path, env=None) -> ReplayReport:
    """Re-simulate from the initial state and logged events; compare with the record."""
    from ovmm.episode import apply_events
    from ovmm.world.env import make_env

    record, _, arrays = _load(Path(episode_dir))
    own = env is None
    env = env or make_env(record["layout"], record["style"])
    try:
        env.reset()
        env.set_state(arrays["initial_state"])
        env.robots[0].composite_controller.reset()
        task = get_task(record["task"], env.kitchen)
        inst = _instance(record)
        kinds, values = arrays["event_kinds"], arrays["event_values"]
        after_drive = int(arrays["marks"][1]) if "marks" in arrays else -1
        nav_success = None
        if after_drive >= 0:
            divergent = apply_events(env, kinds[:after_drive], values[:after_drive],
                                     arrays["event_digests"][:after_drive])
            if divergent is None:
                nav_success = is_visible(inst.target, env.render_ego())
                rest = apply_events(env, kinds[after_drive:], values[after_drive:],
                                    arrays["event_digests"][after_drive:])
                divergent = None if rest is None else after_drive + rest
        else:
            divergent = apply_events(env, kinds, values, arrays["event_digests"])
        final = env.get_state()
        final_equal = divergent is None and np.array_equal(final, arrays["final_state"])
        ran_policy = bool(record["stages"].get("manip"))
        if nav_success is not None and "placement_reachable" in record:
            # Navigation success is judged at the placer's pose: it must have been reached. Records
            # written before that rule judged visibility alone, and replay as they were judged.
            nav_success = nav_success and record["stages"].get("follow", {}).get("status") == "reached"
        replayed = {"manip_success": bool(task.success(env, inst)) if ran_policy else False,
                    "nav_success": bool(nav_success) if nav_success is not None else False}
        recorded = {"manip_success": record["manip_success"], "nav_success": record["nav_success"]}
        outcome_equal = replayed == recorded
        return ReplayReport(identical=final_equal and outcome_equal, divergent_event=divergent,
                            final_state_equal=final_equal, outcome_equal=outcome_equal,
                            recorded=recorded, replayed=replayed)
    finally:
        if own:
            env.close()


def replay_with(episode_dir: str | Path, overrides: list[str]) -> dict:
    """Re-run the episode from its recorded ego frame with other stage settings.

    Returns the new record (placement, driving and manipulation) beside the recorded one.
    """
    from ovmm.episode import RecordingEnv, _Episode, continue_from_capture
    from ovmm.stages import Stages

    episode_dir = Path(episode_dir)
    record, scenario_dict, arrays = _load(episode_dir)
    if "state_before_place" not in arrays:
        raise ValueError(f"{episode_dir}: the episode ended before placement "
                         f"(first failed stage {record['first_failed_stage']!r}); nothing to re-run")
    data = apply_overrides(json.loads(json.dumps(scenario_dict)), overrides,
                           str(episode_dir.parent.parent / "scenario.json"))
    try:
        scenario = scenario_from_dict(data, source=f"{episode_dir} with overrides {overrides}")
    except ScenarioError:
        raise
    ego = np.load(episode_dir / "ego_query.npz")
    frame = EgoFrame(rgb=ego["rgb"], depth_m=ego["depth_m"], segmentation=ego["segmentation"],
                     fixture_names=tuple(str(n) for n in ego["fixture_names"]), K=ego["K"],
                     T_world_camera=ego["T_world_camera"], base_pose=BasePose.from_array(ego["base_pose"]))
    stages = Stages(scenario)
    env = stages.env(record["layout"], record["style"])
    try:
        env.reset()
        env.set_state(arrays["state_before_place"])
        env.robots[0].composite_controller.reset()
        task = get_task(record["task"], env.kitchen)
        inst = _instance(record)
        rec = {k: record[k] for k in ("episode", "seed", "task", "layout", "style", "target", "instruction",
                                      "instance", "start_pose")}
        rec.update({"placer": scenario.placer.type, "follower_mode": scenario.follower.type,
                    "replayed_from": str(episode_dir), "overrides": list(overrides),
                    "stages": {"nav": dict(record["stages"].get("nav", {}))}})
        ep = _Episode(scenario, stages, RecordingEnv(env), task, inst, rec, arrays["state_before_place"], 0.0)
        ep.frame_query = frame
        parsed = record["stages"].get("nav", {}).get("parsed_instruction", inst.instruction)
        out = continue_from_capture(ep, parsed)
        return {"recorded": _outcome(record), "replayed": _outcome(out.record), "record": out.record}
    finally:
        stages.close()


def _outcome(record: dict) -> dict:
    place = record["stages"].get("place", {})
    return {"placer": record.get("placer"), "retrieval_success": record.get("retrieval_success"),
            "placement_reachable": record.get("placement_reachable"), "nav_success": record["nav_success"],
            "manip_success": record["manip_success"], "first_failed_stage": record["first_failed_stage"],
            "predicted_pose": place.get("predicted_pose")}
