import json
import math
from pathlib import Path

import numpy as np
import pytest

from moflo.mobipi import REFERENCE_FORMAT, REFERENCE_TASKS, load_references
from moflo.placer import PlacementContext, make_placer
from ovmm.episode import state_digest
from ovmm.replay import replay_exact
from ovmm.runner import run_scenario
from ovmm.scenario import ScenarioError, load_scenario, scenario_from_dict
from ovmm.world.env import ROBOT_FOOTPRINT
from ovmm.world.geometry import BasePose
from ovmm.world.kitchen import build_kitchen
from ovmm.world.sampler import collision_free
from ovmm.world.tasks import get_task
from ovmm.world.views import SceneViews

ROOT = Path(__file__).parents[2]


class CountingViews:
    """A scene renderer that renders nothing (for synthetic scores) and counts what it was asked."""

    def __init__(self):
        self.renders = 0

    def render(self, poses):
        self.renders += len(poses)
        return [None] * len(poses)


def synthetic_context(views, layout=0, scene_id="l0_s0:"):
    kitchen = build_kitchen(layout, 0)
    return PlacementContext(kitchen=kitchen, task_name="close_drawer",
                            footprint=ROBOT_FOOTPRINT.inflated(0.05), views=views, scene_id=scene_id)


def peak_score(target):
    def score(poses, frames):
        d = np.hypot(poses[:, 0] - target[0], poses[:, 1] - target[1])
        dh = np.abs(np.angle(np.exp(1j * (poses[:, 2] - target[2]))))
        return -d - 0.3 * dh

    return score


def a_free_pose(context, rng):
    x0, x1, y0, y1 = context.kitchen.bounds_m
    while True:
        p = np.array([[rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-math.pi, math.pi)]])
        if collision_free(p, context.occupancy_map, context.robot_footprint)[0]:
            return p[0]


def test_the_search_finds_the_optimum_of_a_synthetic_score_and_keeps_its_budget():
    views = CountingViews()
    ctx = synthetic_context(views)
    target = a_free_pose(ctx, np.random.default_rng(1))
    placer = make_placer("mobipi", n_initial=80, n_optimised=120, batch_size=10, score_fn=peak_score(target))
    placement = placer.place(None, "close the drawer", BasePose(0, 0, 0), ctx)
    assert views.renders == 200 == placement.info["renders"]  # the budget: 80 + 120 renders, no more
    assert placement.info["proposals"] >= 120 and placement.info["stopped"] == "budget"
    initial_best = placement.scores[:80].max()
    assert placement.scores.max() > initial_best  # the optimiser improved on the random stage
    d, dh = placement.pose.distance_to(BasePose.from_array(target))
    assert d < 0.25 and dh < 0.5
    # every rendered candidate is collision-free: colliding proposals are never rendered
    assert collision_free(placement.samples_xyh, ctx.occupancy_map, ctx.robot_footprint).all()


def test_one_pose_per_scene_whatever_the_instruction_or_episode():
    target = np.array([2.0, 2.0, 0.5])
    poses = []
    for instruction, seed in (("close the left drawer", 1), ("close the right drawer", 2)):
        ctx = synthetic_context(CountingViews())
        ctx = PlacementContext(**{**ctx.__dict__, "episode_seed": seed})
        placer = make_placer("mobipi", n_initial=30, n_optimised=10, score_fn=peak_score(target))
        poses.append(placer.place(None, instruction, BasePose(0, 0, 0), ctx).pose)
    assert poses[0] == poses[1]


def test_a_time_budget_stops_the_search_with_the_best_so_far():
    ctx = synthetic_context(CountingViews())
    placer = make_placer("mobipi", n_initial=40, n_optimised=10_000, time_budget_s=0.0,
                         score_fn=peak_score([2.0, 2.0, 0.0]))
    placement = placer.place(None, "", BasePose(0, 0, 0), ctx)
    assert placement.info["stopped"] == "time_budget" and placement.info["renders"] < 10_040


def test_without_a_scene_renderer_it_says_what_it_needs():
    placer = make_placer("mobipi", n_initial=5, n_optimised=0, score_fn=peak_score([0, 0, 0]))
    with pytest.raises(ValueError, match="PlacementContext.views"):
        placer.place(None, "", BasePose(0, 0, 0), synthetic_context(None))


def test_candidate_renders_leave_the_simulator_as_it_was(env_cache):
    from ovmm.world.env import make_env

    twin = make_env(0, 0)  # the same history without the renders
    try:
        envs = [env_cache(0), twin]
        twin.reset()
        action = np.zeros(10)
        action[0] = 0.3
        for env in envs:
            task = get_task("close_drawer", env.kitchen)
            task.apply(env, task.sample(np.random.default_rng(0)))
            env.set_base_pose(BasePose(1.5, 2.0, 1.0))
            for _ in range(3):  # the arm controller's goal is its own state now, not a fresh anchor
                env.step(action)
        env = envs[0]
        before, digest = env.get_state(), state_digest(env)
        assert np.array_equal(before, twin.get_state())
        frames = SceneViews(env).render([BasePose(1.0, 1.5, 0.0), BasePose(2.0, 2.5, 2.0)])
        assert [f.base_pose for f in frames] == [BasePose(1.0, 1.5, 0.0), BasePose(2.0, 2.5, 2.0)]
        assert state_digest(env) == digest and np.array_equal(env.get_state(), before)
        for _ in range(5):
            env.step(action)
            twin.step(action)
        assert np.array_equal(env.get_state(), twin.get_state())  # the steps after are as without renders
    finally:
        twin.close()


def test_an_interrupted_search_restores_the_simulator(env_cache, monkeypatch):
    env = env_cache(0)
    env.set_base_pose(BasePose(1.5, 2.0, 1.0))
    before = env.get_state()
    calls = {"n": 0}
    real = env.render_ego

    def interrupted(antialias=True):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # Ctrl-C in the middle of a decision
        return real(antialias)

    monkeypatch.setattr(env, "render_ego", interrupted)
    ctx = PlacementContext(kitchen=env.kitchen, task_name="close_drawer", footprint=ROBOT_FOOTPRINT,
                           views=SceneViews(env), scene_id="x")
    placer = make_placer("mobipi", n_initial=10, n_optimised=0, score_fn=peak_score([0, 0, 0]))
    with pytest.raises(KeyboardInterrupt):
        placer.place(None, "", env.base_pose(), ctx)
    assert np.array_equal(env.get_state(), before)


def test_shipped_references_cover_the_table_1_tasks():
    refs = load_references(ROOT / "artifacts" / "mobipi" / "references.npz")
    card = json.loads((ROOT / "artifacts" / "mobipi" / "references.json").read_text())
    assert card["format"] == REFERENCE_FORMAT
    for task in REFERENCE_TASKS:
        rgb, depth = refs[task]
        assert rgb.dtype == np.uint8 and rgb.shape[1:] == (128, 128, 3) and len(rgb) == len(depth) >= 5


def test_scenarios_check_the_files_mobipi_names(tmp_path):
    base = {"name": "m", "tasks": ["close_drawer"], "layouts": [0], "placer": {"type": "mobipi"}}
    with pytest.raises(ScenarioError, match=r"placer\.references: no such file"):
        scenario_from_dict({**base, "placer": {"type": "mobipi", "references": str(tmp_path / "none.npz")}})
    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    with pytest.raises(ScenarioError, match=r"placer\.references: .* not an \.npz file"):
        scenario_from_dict({**base, "placer": {"type": "mobipi", "references": str(bad)}})
    with pytest.raises(ScenarioError, match=r"placer\.retriever_weights: .* cannot be read as a torch"):
        scenario_from_dict({**base, "placer": {"type": "mobipi", "retriever_weights": str(bad)}})
    policy = Path(__file__).parents[2] / "artifacts" / "policy" / "bc_transformer.pt"
    with pytest.raises(ScenarioError, match=r"placer\.retriever_weights: .* not a learned-retriever"):
        scenario_from_dict({**base, "placer": {"type": "mobipi", "retriever_weights": str(policy)}})
    with pytest.raises(ScenarioError, match=r"placer\.sampler: unknown value 'cma'; allowed"):
        scenario_from_dict({**base, "placer": {"type": "mobipi", "sampler": "cma"}})


def test_an_episode_with_mobipi_runs_and_replays_exactly(tmp_path, monkeypatch):
    monkeypatch.setenv("OVMM_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "mobipi.yaml"
    path.write_text("""
name: mobipi_tiny
tasks: [close_drawer]
layouts: [0]
episodes: 1
seed: 11
navigator: {type: none}
start: {type: view_pose, jitter_m: 0.1, jitter_rad: 0.1}
placer: {type: mobipi, n_initial: 12, n_optimised: 6, batch_size: 3}
follower: {type: pose_tracking}
policy: {type: scripted_expert}
""")
    out = tmp_path / "run"
    run_scenario(load_scenario(path), out, progress=False)
    episode = next((out / "episodes").iterdir())
    record = json.loads((episode / "record.json").read_text())
    place = record["stages"]["place"]
    assert place["type"] == "mobipi" and place["info"]["renders"] == 18
    assert place["info"]["reference_task"] == "close_drawer"
    assert replay_exact(episode).identical  # the candidate renders are no events of the episode
