"""The placer registry and every registered placer on a real kitchen with a synthetic ego frame."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from moflo.model import PoseModel
from moflo.placer import PLACERS, LearnedPlacer, PlacementContext, make_placer, sampled_cloud
from moflo.pointbert import prepare_points
from ovmm.world.camera import backproject
from ovmm.world.env import ROBOT_FOOTPRINT
from ovmm.world.geometry import BasePose
from ovmm.world.kitchen import build_kitchen
from ovmm.world.occupancy import OccupancyMap
from ovmm.world.sampler import collision_free
from ovmm.world.tasks import get_task

LEARNED_KINDS = {"moflo": "moflo", "velocity_flow": "velocity_flow", "regression": "regression",
                 "n2m": "n2m", "score_only": "score_only"}


@pytest.fixture(scope="module")
def scene(make_frame):
    kitchen = build_kitchen(0, 0)
    task = get_task("close_drawer", kitchen)
    inst = task.sample(np.random.default_rng(0))
    oracle = task.oracle_pose(task.target_fixture(inst), inst.target_role)
    start = BasePose(oracle.x_m - 0.3, oracle.y_m + 0.2, oracle.heading_rad + 0.3)
    context = PlacementContext(kitchen=kitchen, task_name=inst.task, target_fixture=inst.target,
                               target_role=inst.target_role, footprint=ROBOT_FOOTPRINT, episode_seed=7)
    return context, inst, oracle, start, make_frame(start)


@pytest.fixture(scope="module")
def checkpoints(tiny_config, tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    paths = {}
    for name, kind in LEARNED_KINDS.items():
        cfg = tiny_config.with_head(kind, use_language=(name != "n2m"))
        paths[name] = root / f"{name}.pt"
        PoseModel(cfg).save(paths[name])
    return paths


def test_registry():
    assert set(PLACERS) == {"oracle", "random", "reachability", "mobipi", *LEARNED_KINDS}
    with pytest.raises(ValueError, match="known placers: \\['mobipi', 'moflo'"):
        make_placer("mobi_pi")


@pytest.mark.parametrize("name", sorted(LEARNED_KINDS))
def test_learned_placers_refuse_without_a_checkpoint(name):
    with pytest.raises(ValueError, match="checkpoint=<path"):
        make_placer(name)
    assert issubclass(PLACERS[name], LearnedPlacer)


def _valid(placement):
    p = placement.pose
    assert all(math.isfinite(v) for v in (p.x_m, p.y_m, p.heading_rad))
    assert -math.pi <= p.heading_rad < math.pi


@pytest.mark.parametrize("name", sorted(PLACERS))
def test_every_placer_returns_a_valid_pose(name, scene, checkpoints, minilm, env_cache):
    context, inst, oracle, start, frame = scene
    cfg = {}
    if name in LEARNED_KINDS:
        ckpt = {inst.task: checkpoints[name]} if name == "n2m" else checkpoints[name]
        cfg = {"checkpoint": ckpt, "text_encoder": minilm}
    if name == "mobipi":  # renders the scene: a real one, a small budget
        from ovmm.world.views import SceneViews

        env = env_cache(0)
        get_task(inst.task, env.kitchen).apply(env, inst)
        context = dataclasses.replace(context, views=SceneViews(env), scene_id="test")
        cfg = {"n_initial": 8, "n_optimised": 4, "batch_size": 2}
    placer = make_placer(name, **cfg)
    first = placer.place(frame, inst.instruction, start, context)
    _valid(first)
    assert first.placer == name
    # Same episode seed, same answer.
    again = placer.place(frame, inst.instruction, start, context)
    assert first.pose == again.pose


def test_oracle_random_and_reachability_semantics(scene):
    context, inst, oracle, start, frame = scene
    assert make_placer("oracle").place(frame, inst.instruction, start, context).pose == oracle
    rand = make_placer("random", seed=3)
    for k in range(20):
        episode = PlacementContext(**{**context.__dict__, "episode_seed": k})
        p = rand.place(frame, inst.instruction, start, episode)
        local = oracle.to_base(np.array([[p.pose.x_m, p.pose.y_m]]))[0]
        assert np.abs(local).max() <= 0.2 + 1e-9
        assert oracle.distance_to(p.pose)[1] <= math.radians(60) + 1e-9
    reach = make_placer("reachability").place(frame, inst.instruction, start, context)
    fixture = context.fixture()
    assert reach.info["collision_free"]
    assert collision_free(reach.pose.as_array()[None], context.occupancy_map, ROBOT_FOOTPRINT)[0]
    standoff = -np.dot(np.array([reach.pose.x_m, reach.pose.y_m]) - fixture.front_xy_m,
                       [math.cos(fixture.facing_heading_rad), math.sin(fixture.facing_heading_rad)])
    assert 0.30 <= standoff <= 0.85
    heading_off = math.remainder(reach.pose.heading_rad - fixture.facing_heading_rad, 2 * math.pi)
    assert abs(heading_off) <= math.radians(60)


def test_n2m_and_score_only_report_their_samples(scene, checkpoints, minilm):
    context, inst, oracle, start, frame = scene
    n2m_placer = make_placer("n2m", checkpoint={inst.task: checkpoints["n2m"]})
    n2m = n2m_placer.place(frame, "ignored", start, context)
    assert n2m.samples_xyh.shape == (100, 3)
    assert np.all(np.diff(n2m.scores) <= 1e-6)  # ranked by likelihood
    with pytest.raises(ValueError, match="no checkpoint for task 'turn_on_stove'"):
        make_placer("n2m", checkpoint={inst.task: checkpoints["n2m"]}).place(
            frame, "x", start, PlacementContext(**{**context.__dict__, "task_name": "turn_on_stove"}))
    scored = make_placer("score_only", checkpoint=checkpoints["score_only"], text_encoder=minilm,
                         num_candidates=64).place(frame, inst.instruction, start, context)
    assert len(scored.samples_xyh) == 64 and scored.pose == BasePose.from_array(
        scored.samples_xyh[int(np.argmax(scored.scores))])
    assert collision_free(scored.samples_xyh, context.occupancy_map, ROBOT_FOOTPRINT).all()


def test_learned_placer_refuses_a_checkpoint_of_another_head(checkpoints):
    with pytest.raises(ValueError, match="'regression' head; this needs 'moflo'"):
        make_placer("moflo", checkpoint=checkpoints["regression"])


def test_sampled_cloud_is_the_subset_of_the_full_back_projection(make_frame):
    frame = make_frame(BasePose(1.0, 2.0, 0.5), size_px=40)
    for n in (64, 5000):  # fewer and more points than valid pixels
        fast = sampled_cloud(frame, n, np.random.default_rng(4))
        full = prepare_points(backproject(frame), n, np.random.default_rng(4))
        np.testing.assert_allclose(fast, full, atol=1e-6)


def test_repair_moves_an_endpoint_prediction_out_of_collision(scene, checkpoints, minilm):
    context, inst, oracle, start, frame = scene
    placer = make_placer("moflo", checkpoint=checkpoints["moflo"], text_encoder=minilm, repair_m=0.8,
                         goal_rule="raw")
    raw = make_placer("moflo", checkpoint=checkpoints["moflo"], text_encoder=minilm, goal_rule="raw").place(
        frame, inst.instruction, start, context)
    fixed = placer.place(frame, inst.instruction, start, context)
    assert fixed.info["raw_pose"] == raw.pose.to_dict()
    assert collision_free(fixed.pose.as_array()[None], context.occupancy_map, context.robot_footprint)[0]
    moved = fixed.info["repair_moved_m"]
    assert moved == pytest.approx(math.hypot(fixed.pose.x_m - raw.pose.x_m, fixed.pose.y_m - raw.pose.y_m))
    assert fixed.pose.heading_rad == raw.pose.heading_rad


@pytest.mark.parametrize("name", ["moflo", "velocity_flow", "regression"])
def test_backoff_keeps_a_free_goal_and_backs_a_colliding_one_out_along_its_heading(scene, checkpoints,
                                                                                   minilm, name):
    context, inst, oracle, start, frame = scene
    raw = make_placer(name, checkpoint=checkpoints[name], text_encoder=minilm, goal_rule="raw").place(
        frame, inst.instruction, start, context)
    placer = make_placer(name, checkpoint=checkpoints[name], text_encoder=minilm)  # backoff by default
    # On free floor the goal is the raw prediction itself.
    x0, x1, y0, y1 = context.kitchen.bounds_m
    bounds = (x0 - 3, x1 + 3, y0 - 3, y1 + 3)
    open_floor = dataclasses.replace(context, occupancy=OccupancyMap.from_boxes(bounds, []))
    kept = placer.place(frame, inst.instruction, start, open_floor)
    assert kept.pose == raw.pose and kept.info["goal_moved_m"] == 0.0 and kept.info["raw_collision_free"]
    # A wall 0.2 m ahead of the raw goal, across its heading: the raw goal collides.
    h = raw.pose.heading_rad
    wall = (raw.pose.x_m + 0.4 * math.cos(h), raw.pose.y_m + 0.4 * math.sin(h), 0.2, 2.0, h)
    walled = dataclasses.replace(context, occupancy=OccupancyMap.from_boxes(bounds, [wall]))
    fp = context.robot_footprint
    assert not collision_free(raw.pose.as_array()[None], walled.occupancy_map, fp)[0]
    placed = placer.place(frame, inst.instruction, start, walled)
    assert placed.info["raw_pose"] == raw.pose.to_dict() and not placed.info["raw_collision_free"]
    p = placed.pose
    assert placed.info["goal_collision_free"]
    assert collision_free(p.as_array()[None], walled.occupancy_map, fp)[0]
    assert p.heading_rad == h  # the heading is kept ...
    back = np.array([raw.pose.x_m - p.x_m, raw.pose.y_m - p.y_m])
    moved = float(np.hypot(*back))
    assert moved == pytest.approx(placed.info["goal_moved_m"])
    assert np.dot(back, [math.cos(h), math.sin(h)]) == pytest.approx(moved)  # ... and it moved straight back
    # the first free step: one step less collides
    closer = p.as_array() + 0.01 * np.array([math.cos(h), math.sin(h), 0.0])
    assert not collision_free(closer[None], walled.occupancy_map, fp)[0]
    # the paper's rule leaves it in collision
    assert make_placer(name, checkpoint=checkpoints[name], text_encoder=minilm, goal_rule="raw").place(
        frame, inst.instruction, start, walled).pose == raw.pose


def test_unknown_goal_rule_lists_the_rules(checkpoints):
    with pytest.raises(ValueError, match=r"allowed: \['backoff', 'raw'\]"):
        make_placer("moflo", checkpoint=checkpoints["moflo"], goal_rule="nearest")


@pytest.mark.parametrize("name", ["moflo", "regression"])
def test_point_subsets_average_the_endpoints_of_one_batch(scene, checkpoints, minilm, name):
    context, inst, oracle, start, frame = scene
    one = make_placer(name, checkpoint=checkpoints[name], text_encoder=minilm, goal_rule="raw")
    four = make_placer(name, checkpoint=checkpoints[name], text_encoder=minilm, goal_rule="raw",
                       point_subsets=4)
    single = one.place(frame, inst.instruction, start, context)
    placed = four.place(frame, inst.instruction, start, context)
    ends = placed.samples_xyh
    assert ends.shape == (4, 3)
    # the first subset is the single-subset placer's own draw, predicted in the same batch
    np.testing.assert_allclose(ends[0], single.pose.as_array(), atol=1e-4)
    # each row is what one subset alone gives: re-encode the same draws one at a time
    model = one.models[""]
    rng = one.rng(context)
    n = model.config.visual.num_points
    from moflo.model import encode_observation
    from moflo.pose import ORIGIN, RelativePoseCodec

    codec = RelativePoseCodec(start, model.config.head.pose_scale_m)
    enc = []
    for _ in range(4):
        tokens = encode_observation(model, sampled_cloud(frame, n, rng), inst.instruction, minilm,
                                    points_prepared=True)
        enc.append(model.predict(tokens, torch.from_numpy(ORIGIN)[None]).numpy()[0])
    np.testing.assert_allclose(ends, codec.decode_xyh(np.array(enc)), atol=1e-4)
    # the goal is the mean endpoint
    mean = codec.decode(np.mean(enc, 0))
    assert placed.pose.distance_to(mean)[0] < 1e-5 and placed.pose.distance_to(mean)[1] < 1e-5
    assert placed.info["subset_position_sd_m"] == pytest.approx(
        np.sqrt(((ends[:, :2] - ends[:, :2].mean(0)) ** 2).sum(1).mean()), rel=1e-4)
    with pytest.raises(ValueError, match="point_subsets must be at least 1"):
        make_placer(name, checkpoint=checkpoints[name], point_subsets=0)


def test_every_placer_has_settings_whose_fields_it_takes():
    import inspect

    from moflo.settings import PLACER_SETTINGS, LearnedSettings

    assert set(PLACER_SETTINGS) == set(PLACERS)
    for name, settings in PLACER_SETTINGS.items():
        params = inspect.signature(PLACERS[name].__init__).parameters
        takes_any = any(p.kind is p.VAR_KEYWORD for p in params.values())
        mro_params = set().union(*(inspect.signature(c.__init__).parameters for c in PLACERS[name].__mro__
                                   if "__init__" in vars(c)))
        for field in dataclasses.fields(settings):
            if field.name != "type":
                assert field.name in params or (takes_any and field.name in mro_params), (name, field.name)
        assert issubclass(settings, LearnedSettings) == issubclass(PLACERS[name], LearnedPlacer), name


def test_backoff_takes_the_nearest_free_pose_when_the_line_behind_is_blocked(scene, checkpoints, minilm):
    context, inst, oracle, start, frame = scene
    raw = make_placer("moflo", checkpoint=checkpoints["moflo"], text_encoder=minilm, goal_rule="raw").place(
        frame, inst.instruction, start, context).pose
    h = raw.heading_rad
    # a thin wall along the heading line, through the raw goal and 0.8 m behind it: free on both sides
    cx, cy = raw.x_m - 0.4 * math.cos(h), raw.y_m - 0.4 * math.sin(h)
    x0, x1, y0, y1 = context.kitchen.bounds_m
    occ = OccupancyMap.from_boxes((x0 - 3, x1 + 3, y0 - 3, y1 + 3), [(cx, cy, 0.6, 0.02, h)])
    walled = dataclasses.replace(context, occupancy=occ)
    placed = make_placer("moflo", checkpoint=checkpoints["moflo"], text_encoder=minilm,
                         backoff_max_m=0.5).place(
        frame, inst.instruction, start, walled)
    assert not placed.info["raw_collision_free"] and placed.info["goal_collision_free"]
    assert placed.pose.heading_rad == h and 0 < placed.info["goal_moved_m"] <= 0.5
    back = np.array([raw.x_m - placed.pose.x_m, raw.y_m - placed.pose.y_m])
    assert abs(np.dot(back, [-math.sin(h), math.cos(h)])) > 0.2  # moved sideways, off the blocked line
