"""Scripted demonstrations in robomimic's HDF5 layout, spread MimicGen-style over start poses.

For each task and training layout, episodes start from a base pose drawn from
:data:`BASE_POSE_DISTRIBUTION` around the expert start pose (uniform +-5 cm in x and y of that
pose's frame, +-5 degrees of heading) with the fixtures' start states from ``task.sample``; the
scripted expert (:mod:`manip.experts`) runs it and only successful episodes are kept.

File layout (robomimic)::

    data.attrs: env_args (JSON), total, counts (JSON: per "task/layout" demos kept and attempts
                made), obs_keys, base_pose_distribution (JSON), seed
    data/demo_<i>/obs/<key>  (T, ...)  see manip.obs.OBS_KEYS
    data/demo_<i>/actions    (T, 10)
    data/demo_<i>/states     (T, state_dim)  OvmmKitchen.get_state() before each action
    data/demo_<i>/rewards    (T,)  1 where the task predicate holds after the step
    data/demo_<i>/dones      (T,)  1 on the last step
    data/demo_<i>.attrs: num_samples, task, instruction, layout, style, target, target_role,
                         base_pose (JSON), attempt, model_file (kitchen layout/style key)
    mask/train, mask/valid   byte strings of demo names (every 10th demo of a task/layout is valid)

DART-style demos (``noise=ActionNoise(...)``): the env executes the expert's action plus Gaussian
noise while the file records the clean action, so the policy sees the expert recover from the
states its own errors lead to. :func:`merge_demos` concatenates files (e.g. clean + noisy) into one
training file.

Resuming: attempt ``k`` of (task, layout) is seeded by ``(seed, task index, layout, k)``, so
re-running the same call replays nothing already tried: it reads the per-(task, layout) counts
and continues. Each demo is written completely, then the counts, then the file is flushed; a
demo group without ``num_samples`` (an interrupted write) is deleted on resume.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from manip.experts import ActionNoise, expert_start_pose, make_expert, run_expert_episode
from manip.obs import OBS_KEYS, low_dim_obs
from ovmm.world.env import ACTION_DIM, make_env
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import TASKS, get_task

__all__ = ["BASE_POSE_DISTRIBUTION", "generate_demos", "low_dim_obs", "merge_demos", "sample_base_pose"]

#: The training distribution of start poses, stored in the dataset's metadata.
BASE_POSE_DISTRIBUTION = {
    "centre": "expert start pose (manip.experts.expert_start_pose: the task's oracle pose)",
    "frame": "the centre pose's own frame (x forward, y left)",
    "x_m": [-0.05, 0.05], "y_m": [-0.05, 0.05], "heading_rad": [-math.radians(5), math.radians(5)],
    "law": "independent uniform",
}
VALID_EVERY = 10
STYLE_ID = 0  # low-dimensional observations do not depend on the style
#: Attempts per requested demo before giving up on a (task, layout); off the oracle pose the
#: disambiguation drawers succeed in about half the episodes.
MAX_ATTEMPTS_PER_DEMO = 4


def sample_base_pose(centre: BasePose, rng: np.random.Generator) -> BasePose:
    """Draw a start pose from :data:`BASE_POSE_DISTRIBUTION` around ``centre``."""
    d = BASE_POSE_DISTRIBUTION
    dx, dy = rng.uniform(*d["x_m"]), rng.uniform(*d["y_m"])
    dh = rng.uniform(*d["heading_rad"])
    c, s = math.cos(centre.heading_rad), math.sin(centre.heading_rad)
    return BasePose.from_array([centre.x_m + c * dx - s * dy, centre.y_m + s * dx + c * dy,
                                centre.heading_rad + dh])


def _env_args(env, layouts) -> dict:
    return {
        "env_name": "OvmmKitchen",
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_kwargs": {
            "layout_ids": list(layouts), "style_id": STYLE_ID,
            "control_freq": int(round(1.0 / env.control_timestep)),
            "osc_updates_per_step": env.osc_updates_per_step,
            "controller": "OSC_POSE arm (delta, base frame; input 1 = 0.05 m / 0.5 rad), gripper -1 "
                          "open +1 closed, base velocity (forward m/s, left m/s, yaw rad/s)",
            "action_dim": ACTION_DIM,
        },
    }


def _open(out_path: Path, seed: int) -> h5py.File:
    f = h5py.File(out_path, "a")
    data = f.require_group("data")
    if "seed" in data.attrs and int(data.attrs["seed"]) != seed:
        f.close()
        raise ValueError(f"{out_path} was generated with seed {int(data.attrs['seed'])}, not {seed}; "
                         "use another file or the same seed to resume")
    data.attrs["seed"] = seed
    for name in [n for n in data if "num_samples" not in data[n].attrs]:
        del data[name]  # an interrupted write
    return f


def _counts(data: h5py.Group) -> dict[str, list[int]]:
    """Per "task/layout": [demos kept, attempts made], reconciled with the demos present."""
    counts = json.loads(data.attrs.get("counts", "{}"))
    kept: dict[str, int] = {}
    last: dict[str, int] = {}
    for name in data:
        a = data[name].attrs
        key = f"{a['task']}/{int(a['layout'])}"
        kept[key] = kept.get(key, 0) + 1
        last[key] = max(last.get(key, -1), int(a["attempt"]))
    for key in set(counts) | set(kept):
        tried = counts.get(key, [0, 0])[1]
        counts[key] = [kept.get(key, 0), max(tried, last.get(key, -1) + 1)]
    return counts


def _write_masks(f: h5py.File) -> None:
    data = f["data"]
    names = sorted(data, key=lambda n: int(n.split("_")[1]))
    valid = [n for n in names if int(data[n].attrs["index_in_cell"]) % VALID_EVERY == VALID_EVERY - 1]
    train = [n for n in names if n not in set(valid)]
    mask = f.require_group("mask")
    for key, items in (("train", train), ("valid", valid)):
        if key in mask:
            del mask[key]
        mask.create_dataset(key, data=np.array(items, dtype="S"))


def _write_demo(data: h5py.Group, index: int, res, attrs: dict) -> None:
    g = data.create_group(f"demo_{index}")
    obs = g.create_group("obs")
    for k, v in res.obs.items():
        obs.create_dataset(k, data=v)
    g.create_dataset("actions", data=res.actions)
    g.create_dataset("states", data=res.states)
    g.create_dataset("rewards", data=res.rewards)
    g.create_dataset("dones", data=res.dones)
    for k, v in attrs.items():
        g.attrs[k] = v
    g.attrs["num_samples"] = res.steps  # written last: marks the demo complete


def generate_demos(tasks, layouts, per_layout: int, out_path, seed: int, progress: bool = True,
                   noise: ActionNoise | None = None) -> dict:
    """Generate (or continue) ``per_layout`` successful demos per task and layout into ``out_path``.

    Args:
        tasks: task names, or ``"all"``.
        layouts: layout ids (normally the training layouts 0-4).
        per_layout: successful demos wanted per (task, layout).
        out_path: HDF5 file; an existing file made with the same seed is continued.
        seed: master seed.
        progress: show a tqdm bar over demos.
        noise: DART-style noise on the executed actions (the recorded actions stay the expert's);
            a file is made with one noise setting (stored in ``data.attrs["action_noise"]``).

    Returns:
        Per "task/layout": [demos kept, attempts made].
    """
    tasks = sorted(TASKS) if tasks == "all" else list(tasks)
    layouts = list(layouts)
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"unknown tasks {unknown}; valid tasks: {sorted(TASKS)}")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    f = _open(out_path, seed)
    try:
        data = f["data"]
        noise_json = json.dumps(dataclasses.asdict(noise or ActionNoise()))
        if len(data) and data.attrs.get("action_noise", json.dumps(dataclasses.asdict(ActionNoise()))) \
                != noise_json:
            raise ValueError(f"{out_path} was generated with action noise {data.attrs.get('action_noise')}, "
                             f"not {noise_json}; use another file")
        data.attrs["action_noise"] = noise_json
        counts = _counts(data)
        data.attrs["obs_keys"] = json.dumps(OBS_KEYS)
        data.attrs["base_pose_distribution"] = json.dumps(BASE_POSE_DISTRIBUTION)
        todo = sum(max(0, per_layout - counts.get(f"{t}/{lay}", [0, 0])[0]) for t in tasks for lay in layouts)
        bar = tqdm(total=todo, desc="demos", disable=not progress)
        next_index = 1 + max((int(n.split("_")[1]) for n in data), default=-1)
        known = (json.loads(data.attrs["env_args"])["env_kwargs"]["layout_ids"]
                 if "env_args" in data.attrs else [])
        all_layouts = sorted(set(layouts) | set(known))
        for lay in layouts:
            if all(counts.get(f"{t}/{lay}", [0, 0])[0] >= per_layout for t in tasks):
                continue
            env = make_env(lay, STYLE_ID)
            data.attrs["env_args"] = json.dumps(_env_args(env, all_layouts))
            for t in tasks:
                key = f"{t}/{lay}"
                kept, tried = counts.get(key, [0, 0])
                task = get_task(t, env.kitchen)
                while kept < per_layout and tried < MAX_ATTEMPTS_PER_DEMO * per_layout:
                    rng = np.random.default_rng([seed, sorted(TASKS).index(t), lay, tried])
                    inst = task.sample(rng, "train")
                    centre = expert_start_pose(task, task.target_fixture(inst), inst.target_role)
                    pose = sample_base_pose(centre, rng)
                    res = run_expert_episode(env, task, inst, make_expert(t), pose, task.horizon_steps,
                                             record=True, noise=noise, rng=rng)
                    if res.success:
                        _write_demo(data, next_index, res, {
                            "task": t, "instruction": inst.instruction, "layout": lay,
                            "style": STYLE_ID, "target": inst.target, "target_role": inst.target_role,
                            "base_pose": json.dumps(pose.to_dict()), "attempt": tried,
                            "index_in_cell": kept, "instance": json.dumps(inst.to_dict()),
                        })
                        next_index += 1
                        kept += 1
                        bar.update(1)
                    tried += 1
                    counts[key] = [kept, tried]
                    data.attrs["counts"] = json.dumps(counts)
                    data.attrs["total"] = int(sum(data[n].attrs["num_samples"] for n in data))
                    _write_masks(f)
                    f.flush()
            env.close()
        bar.close()
        return counts
    finally:
        f.close()


def _derived_obs(g: h5py.Group, key: str) -> np.ndarray:
    """An observation key a demo predates, recomputed from its stored states (see :mod:`manip.obs`)."""
    if key == "target_latched":
        # The env state's last value is the microwave latch (OvmmKitchen.get_state).
        on = g["states"][:, -1] if g.attrs["task"] == "turn_on_microwave" else np.zeros(len(g["states"]))
        return np.asarray(on, dtype=np.float32)[:, None]
    raise ValueError(f"observation {key!r} cannot be derived from stored states")


def merge_demos(paths, out_path, skip: dict | None = None) -> dict[str, int]:
    """Concatenate demo files into a new one, adding observation keys older files lack.

    Demos are renumbered in order (file by file), keep their attributes (plus ``source`` and
    ``action_noise``) and their train/valid split. Keys of :data:`manip.obs.OBS_KEYS` a demo lacks
    are derived from its stored states (:func:`_derived_obs`).

    Args:
        paths: demo files (:func:`generate_demos`).
        out_path: the merged file; must not exist.
        skip: ``{path: [task, ...]}``: tasks whose demos are left out of that file.

    Returns:
        Demos per task in the merged file.
    """
    out_path = Path(out_path)
    if out_path.exists():
        raise FileExistsError(f"{out_path} exists; merge into a new file")
    per_task: dict[str, int] = {}
    valid_out: list[str] = []
    with h5py.File(out_path, "w") as out:
        data_out = out.create_group("data")
        sources, counts, total, index = [], {}, 0, 0
        for path in paths:
            with h5py.File(path, "r") as f:
                data = f["data"]
                noise = data.attrs.get("action_noise", json.dumps(dataclasses.asdict(ActionNoise())))
                valid = {n.decode() for n in f["mask/valid"][()]} if "mask/valid" in f else set()
                for key in ("env_args", "obs_keys", "base_pose_distribution"):
                    if key in data.attrs and key not in data_out.attrs:
                        data_out.attrs[key] = data.attrs[key]
                sources.append({"path": str(path), "seed": int(data.attrs["seed"]), "action_noise": noise,
                                "counts": json.loads(data.attrs.get("counts", "{}"))})
                for name in sorted(data, key=lambda n: int(n.split("_")[1])):
                    g = data[name]
                    if str(g.attrs["task"]) in (skip or {}).get(str(path), ()):
                        continue
                    new = f"demo_{index}"
                    f.copy(g, data_out, name=new)
                    for key in OBS_KEYS:
                        if key not in data_out[new]["obs"]:
                            data_out[new]["obs"].create_dataset(key, data=_derived_obs(g, key))
                    data_out[new].attrs["source"] = f"{path}:{name}"
                    data_out[new].attrs["action_noise"] = noise
                    if name in valid:
                        valid_out.append(new)
                    task = str(g.attrs["task"])
                    per_task[task] = per_task.get(task, 0) + 1
                    total += int(g.attrs["num_samples"])
                    index += 1
                for key, (kept, tried) in json.loads(data.attrs.get("counts", "{}")).items():
                    counts[f"{key}@{Path(path).name}"] = [kept, tried]
        data_out.attrs["obs_keys"] = json.dumps(OBS_KEYS)
        data_out.attrs["sources"] = json.dumps(sources)
        data_out.attrs["counts"] = json.dumps(counts)
        data_out.attrs["total"] = total
        names = [f"demo_{i}" for i in range(index)]
        mask = out.create_group("mask")
        mask.create_dataset("train", data=np.array([n for n in names if n not in set(valid_out)], dtype="S"))
        mask.create_dataset("valid", data=np.array(valid_out, dtype="S"))
    return per_task
