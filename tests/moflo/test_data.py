"""Placement-corpus generation (fields, shapes, both-prompt pairing), splits, weights and the token cache."""

import numpy as np
import pytest
import torch

from moflo.corpus import (
    NO_ROLLOUTS,
    PlacementData,
    arrays_sha256,
    join_rollout_weights,
    merge_corpora,
    refresh_oracle_targets,
    save_corpus,
    split_by_scene,
)
from moflo.data import QueryDistribution, render_corpus
from moflo.pointbert import PointBertEncoder
from moflo.pose import decode_relative
from moflo.tokens import build_token_cache, load_token_cache
from ovmm.files import file_sha256
from ovmm.world.kitchen import build_kitchen
from ovmm.world.tasks import get_task


@pytest.fixture(scope="module")
def corpus(tiny_config, minilm):
    # minilm first: importing transformers (triton) after the renderer's GL context segfaults.
    return render_corpus(
        ("close_drawer", "close_drawer_disambig"),
        (0,),
        (0,),
        3,
        seed=0,
        num_points=tiny_config.visual.num_points,
        exact_view=True,
    )


def test_main_task_tuples_have_documented_fields(corpus, tiny_config, tmp_path):
    path = tmp_path / "c.npz"
    save_corpus(path, corpus, {"seed": 0})
    data = PlacementData.load(path)
    assert data.meta["weights_source"] == NO_ROLLOUTS
    a = data.arrays
    n_obs = data.num_observations
    assert a["points"].shape == (n_obs, tiny_config.visual.num_points, 6) and a["points"].dtype == np.float16
    assert a["obs_x0_xyh"].shape == (n_obs, 3) and a["tuple_x1_xyh"].shape == (len(data), 3)
    kitchen = build_kitchen(0, 0)
    task = get_task("close_drawer", kitchen)
    drawer = np.flatnonzero(a["obs_task"] == "close_drawer")
    centres = a["obs_centre"][drawer]
    assert (centres != "nav").sum() == 3 * len(task.candidates())  # 3 x0 per target fixture
    # plus round(main_nav_per_view x 1 start-view draw) navigator-handover draws, each showing its target
    assert (centres == "nav").sum() == len(task.candidates())
    for obs in drawer[centres == "nav"]:
        scene_target = str(a["obs_scene"][obs]).split("/")[-1]
        assert set(a["tuple_target"][a["tuple_obs"] == obs]) == {scene_target}
    # Every rendered view is paired with every training paraphrase, x1 the target's oracle.
    t = data.tuple(int(np.flatnonzero(a["tuple_obs"] == drawer[0])[0]))
    assert set(t) >= {"o", "instruction", "x0", "x1", "w"}
    assert t["o"].shape == (tiny_config.visual.num_points, 6) and t["w"] == 1.0
    same = a["tuple_obs"] == drawer[0]
    assert sorted(a["texts"][a["tuple_text"][same]]) == sorted(task.train_instructions)
    oracle = task.oracle_pose(kitchen.fixture(t["target"]), "slide")
    assert t["x1"].distance_to(oracle)[0] < 1e-9
    # x0 within the documented boxes: around the oracle (<= 0.64 m) or the 1.5 m start view.
    dist = QueryDistribution()
    assert abs(t["x0"].heading_rad - oracle.heading_rad) <= dist.around_oracle.heading_half_rad + 1e-9
    x0, x1 = data.encoded_poses(scale_m=1.0)
    assert x0.shape == x1.shape == (len(data), 4)
    # Robot-centric: every x0 is the origin; x1 decodes back to the world through the tuple's x0.
    assert np.allclose(x0, [0.0, 0.0, 1.0, 0.0])
    back = decode_relative(a["obs_x0_xyh"][a["tuple_obs"]], x1, 1.0)
    assert np.allclose(back[:, :2], a["tuple_x1_xyh"][:, :2], atol=1e-5)
    assert np.isfinite(a["points"].astype(np.float32)).all()


def test_disambig_emits_both_prompts_per_view(corpus):
    a = corpus
    kitchen = build_kitchen(0, 0)
    task = get_task("close_drawer_disambig", kitchen)
    left, right = (f.name for f in task.candidates())
    dis = np.flatnonzero(a["obs_task"] == "close_drawer_disambig")
    # 3 per prompt: round(0.65 * 3) = 2 around the view pose (shared by both prompts), 1 per side,
    # and two navigator-handover draws per view draw.
    centres = a["obs_centre"][dis]
    assert sorted(centres) == ["nav"] * 4 + ["oracle", "oracle", "view", "view_exact"]
    exact = dis[centres == "view_exact"][0]
    assert np.allclose(a["obs_x0_xyh"][exact], task.view_pose().as_array())
    for obs in dis[np.isin(centres, ["view", "view_exact"])]:
        rows = np.flatnonzero(a["tuple_obs"] == obs)
        targets = a["tuple_target"][rows]
        assert set(targets) == {left, right}
        texts = a["texts"][a["tuple_text"][rows]]
        assert all(("left" in s) == (tg == left) for s, tg in zip(texts, targets, strict=True))
        assert not np.allclose(
            a["tuple_x1_xyh"][rows][targets == left][0], a["tuple_x1_xyh"][rows][targets == right][0]
        )
    for obs in dis[centres == "oracle"]:
        assert len(set(a["tuple_target"][a["tuple_obs"] == obs])) == 1
    for obs in dis[centres == "nav"]:  # paired with the prompts of the drawers it shows, at least one
        assert set(a["tuple_target"][a["tuple_obs"] == obs]) <= {left, right}
        assert (a["tuple_obs"] == obs).any()


def test_split_by_scene_and_rollout_weights(corpus):
    train, val, scenes = split_by_scene(corpus, 0.34, np.random.default_rng(0))
    assert scenes and not set(train["obs_scene"]) & set(val["obs_scene"])
    assert len(train["tuple_obs"]) + len(val["tuple_obs"]) == len(corpus["tuple_obs"])
    assert train["tuple_obs"].max() < len(train["obs_task"])
    target = str(corpus["tuple_target"][0])
    joined, info = join_rollout_weights(corpus, {("close_drawer", 0, target): False}, "test")
    w = joined["tuple_weight"]
    assert np.allclose(np.unique(w), [0.3, 1.0]) and info["weights_source"] == "test"
    drawer_task = corpus["obs_task"][corpus["tuple_obs"]] == "close_drawer"
    assert np.allclose(w[drawer_task & (corpus["tuple_target"] == target)], 0.3)
    assert np.allclose(w[~drawer_task], 1.0)  # the disambiguation task's key is another one


def test_token_cache_round_trip(corpus, tiny_config, minilm, tmp_path):
    path = tmp_path / "c.npz"
    save_corpus(path, corpus, {})
    data = PlacementData.load(path)
    torch.manual_seed(0)
    enc = PointBertEncoder(tiny_config.visual).eval()
    cache_path = build_token_cache(data, enc, minilm, tmp_path / "c.tokens.npz")
    cache = load_token_cache(cache_path, data, enc)
    assert cache["visual"].shape == (
        data.num_observations,
        tiny_config.visual.num_groups + 1,
        tiny_config.visual.trans_dim,
    )
    with torch.no_grad():
        direct = enc(torch.from_numpy(data.arrays["points"][:2].astype(np.float32)))
    assert np.allclose(cache["visual"][:2].astype(np.float32), direct.numpy(), atol=2e-2)
    text, mask = minilm.encode(list(data.arrays["texts"][:3]))
    assert np.allclose(cache["text"][:3].astype(np.float32), text.numpy(), atol=1e-2)
    assert (cache["text_mask"][:3] == mask.numpy()).all()
    other = PointBertEncoder(tiny_config.visual)
    with pytest.raises(ValueError, match="another Point-BERT"):
        load_token_cache(cache_path, data, other)


def test_refresh_oracle_targets_restores_current_oracles(corpus):
    stale = dict(corpus)
    stale["tuple_x1_xyh"] = corpus["tuple_x1_xyh"] + np.array([0.1, 0.0, 0.0])
    fresh, moved = refresh_oracle_targets(stale)
    assert moved == len(corpus["tuple_obs"])
    assert np.allclose(fresh["tuple_x1_xyh"], corpus["tuple_x1_xyh"])


def test_arrays_sha256_sees_the_data_not_the_metadata(corpus, tmp_path):
    save_corpus(tmp_path / "a.npz", corpus, {"command": "python -m moflo.data --out a"})
    save_corpus(tmp_path / "b.npz", corpus, {"command": "python -m moflo.data --out b"})
    assert file_sha256(tmp_path / "a.npz") != file_sha256(tmp_path / "b.npz")
    assert arrays_sha256(tmp_path / "a.npz") == arrays_sha256(tmp_path / "b.npz")
    moved = {**corpus, "obs_x0_xyh": corpus["obs_x0_xyh"] + np.float32(1e-3)}
    save_corpus(tmp_path / "c.npz", moved, {"command": "python -m moflo.data --out a"})
    assert arrays_sha256(tmp_path / "c.npz") != arrays_sha256(tmp_path / "a.npz")
    merge_corpora([tmp_path / "a.npz", tmp_path / "c.npz"], tmp_path / "m.npz")
    parts = PlacementData.load(tmp_path / "m.npz").meta["merged_from"]
    assert [p["arrays_sha256"] for p in parts] == [arrays_sha256(tmp_path / "a.npz"),
                                                   arrays_sha256(tmp_path / "c.npz")]


def test_merge_corpora_keeps_every_tuple_and_its_text(corpus, tmp_path):
    train, val, _ = split_by_scene(corpus, 0.34, np.random.default_rng(0))
    val = {**val, "texts": val["texts"][::-1].copy(),  # another paraphrase order
           "tuple_text": (len(val["texts"]) - 1 - val["tuple_text"]).astype(np.int32)}
    save_corpus(tmp_path / "a.npz", train, {"seed": 0})
    save_corpus(tmp_path / "b.npz", val, {"seed": 1})
    record = merge_corpora([tmp_path / "a.npz", tmp_path / "b.npz"], tmp_path / "m.npz")
    merged = PlacementData.load(tmp_path / "m.npz")
    assert record["counts"]["tuples"] == len(train["tuple_obs"]) + len(val["tuple_obs"])
    assert merged.num_observations == len(train["obs_task"]) + len(val["obs_task"])
    assert [m["meta"]["seed"] for m in merged.meta["merged_from"]] == [0, 1]
    for part, offset_t, offset_o in ((train, 0, 0), (val, len(train["tuple_obs"]), len(train["obs_task"]))):
        for i in (0, len(part["tuple_obs"]) - 1):
            t = merged.tuple(offset_t + i)
            assert t["instruction"] == part["texts"][part["tuple_text"][i]]
            assert t["obs"] == offset_o + part["tuple_obs"][i]
            assert np.array_equal(merged.arrays["points"][t["obs"]], part["points"][part["tuple_obs"][i]])
    clean = merge_corpora([tmp_path / "a.npz", tmp_path / "b.npz"], tmp_path / "clean.npz",
                          exclude_scenes_of=[tmp_path / "b.npz"])
    assert clean["counts"]["tuples"] == len(train["tuple_obs"])  # a and b share no scene
    assert PlacementData.load(tmp_path / "clean.npz").meta["excluded"]["observations_dropped"][
        str(tmp_path / "b.npz")] == len(val["obs_task"])
    with pytest.raises(ValueError, match="overwrite"):
        merge_corpora([tmp_path / "a.npz", tmp_path / "m.npz"], tmp_path / "m.npz")
    small = {**val, "points": val["points"][:, :8]}
    save_corpus(tmp_path / "c.npz", small, {})
    with pytest.raises(ValueError, match="point shapes"):
        merge_corpora([tmp_path / "a.npz", tmp_path / "c.npz"], tmp_path / "n.npz")
