"""Corpora of several point subsets per observation: rendering, splits, token caches, training and evaluation.

A head trained on one fixed subset per observation meets a fresh draw at run time; these corpora
keep K independent draws so training can show it several (``TrainSettings.random_subset``).
"""

import numpy as np
import pytest
import torch

from moflo.batches import load_token_set
from moflo.checkpoint import load_pose_model
from moflo.corpus import PlacementData, save_corpus, split_by_scene
from moflo.data import render_corpus
from moflo.evaluate import evaluate_placer
from moflo.pointbert import PointBertEncoder, save_pointbert
from moflo.tokens import build_token_cache, load_token_cache, observation_centres
from moflo.train import _teacher_targets, train
from moflo.train_settings import TrainSettings

K = 3


def _render(tiny_config, subsets):
    return render_corpus(("close_drawer",), (0,), (0,), 2, seed=4, num_points=tiny_config.visual.num_points,
                         subsets=subsets)


@pytest.fixture(scope="module")
def corpora(tiny_config, minilm, tmp_path_factory):
    # minilm first: importing transformers (triton) after the renderer's GL context segfaults.
    root = tmp_path_factory.mktemp("subsets")
    one, many = _render(tiny_config, 1), _render(tiny_config, K)
    for name, arrays in (("one", one), ("many", many)):
        for split in ("train", "val"):
            save_corpus(root / name / f"main_{split}.npz", arrays, {"split": split})
    save_pointbert(PointBertEncoder(tiny_config.visual), root / "pointbert.pt")
    return root, one, many


def test_extra_subsets_are_independent_draws_and_leave_the_first_unchanged(corpora, tiny_config):
    _, one, many = corpora
    n_obs, p = len(one["obs_task"]), tiny_config.visual.num_points
    assert "points_extra" not in one
    assert many["points_extra"].shape == (n_obs, K - 1, p, 6) and many["points_extra"].dtype == np.float16
    # subset 0, the poses and the tuples are exactly those of a one-subset corpus of the same seed
    for key in ("points", "obs_x0_xyh", "tuple_x1_xyh", "tuple_obs"):
        assert np.array_equal(one[key], many[key])
    # the extra subsets are other draws of the same cloud: other points, the same scene in the mean
    first, second = many["points"].astype(np.float32), many["points_extra"][:, 0].astype(np.float32)
    assert not np.array_equal(first, second)
    assert np.abs(first[..., :3].mean(1) - second[..., :3].mean(1)).max() < 0.25


def test_split_keeps_subsets_with_their_observation(corpora):
    _, _, many = corpora
    train_a, val_a, _ = split_by_scene(many, 0.5, np.random.default_rng(0))
    for part in (train_a, val_a):
        assert len(part["points_extra"]) == len(part["points"]) == len(part["obs_task"])
        for i in range(len(part["points"])):
            j = int(np.flatnonzero((many["obs_x0_xyh"] == part["obs_x0_xyh"][i]).all(1))[0])
            assert np.array_equal(part["points_extra"][i], many["points_extra"][j])


def test_token_cache_and_centres_cover_every_subset(corpora, tiny_config, minilm, tmp_path):
    root, _, _ = corpora
    data = PlacementData.load(root / "many" / "main_train.npz")
    assert data.point_subsets == K
    with pytest.raises(ValueError, match="out of range"):
        data.subset_points(K)
    torch.manual_seed(0)
    enc = PointBertEncoder(tiny_config.visual).eval()
    cache = load_token_cache(build_token_cache(data, enc, minilm, tmp_path / "t.npz"), data, enc)
    g, d = tiny_config.visual.num_groups + 1, tiny_config.visual.trans_dim
    assert cache["visual_extra"].shape == (data.num_observations, K - 1, g, d)
    with torch.no_grad():
        direct = enc(torch.from_numpy(data.subset_points(2)[:2].astype(np.float32)))
    assert np.allclose(cache["visual_extra"][:2, 1].astype(np.float32), direct.numpy(), atol=2e-2)
    centres = observation_centres(data, tiny_config.visual)
    assert centres.shape == (data.num_observations, K, tiny_config.visual.num_groups, 3)
    assert np.array_equal(observation_centres(data, tiny_config.visual), centres)  # read back from its cache
    assert not np.allclose(centres[:, 0], centres[:, 1])


def test_random_subset_training_needs_subsets_and_reflows_onto_their_mean(corpora, tiny_config, tmp_path):
    root, _, _ = corpora
    settings = TrainSettings(epochs=2, batch=16, lr=3e-3, seed=0, random_subset=True)
    with pytest.raises(ValueError, match="--point-subsets"):
        train(root / "one" / "main_train.npz", root / "one" / "main_val.npz", tmp_path / "one", tiny_config,
              settings, root / "pointbert.pt", log=lambda s: None)
    args = (root / "many" / "main_train.npz", root / "many" / "main_val.npz")
    first = train(*args, tmp_path / "flow", tiny_config, settings, root / "pointbert.pt", log=lambda s: None)
    assert np.isfinite(first["best"]["val_loss"])
    teacher = load_pose_model(first["best_path"]).eval()
    data = load_token_set(args[0], teacher, settings)
    assert data.point_subsets == K
    mean = _teacher_targets(teacher, data, True, subset_mean=True)
    idx = torch.arange(len(data))
    with torch.no_grad():
        per_subset = torch.stack([teacher.teacher_targets(data.tokens(idx, True, k), data.x0[idx])
                                  for k in range(K)])
    assert torch.allclose(mean, per_subset.mean(0), atol=1e-5)
    assert not torch.allclose(per_subset[0], per_subset[1])  # the subsets do move the prediction
    reflowed = train(*args, tmp_path / "reflow", tiny_config,
                     TrainSettings(epochs=1, batch=16, lr=1e-3, seed=0, reflow=True, random_subset=True),
                     init_from=first["best_path"], log=lambda s: None)
    assert np.isfinite(reflowed["best"]["val_loss"])


def test_evaluation_averages_the_stored_subsets(corpora, tiny_config, tmp_path, minilm):
    root, _, _ = corpora
    many_dir = root / "many"
    run = train(many_dir / "main_train.npz", many_dir / "main_val.npz", tmp_path / "run", tiny_config,
                TrainSettings(epochs=1, batch=16, seed=0), root / "pointbert.pt", log=lambda s: None)
    args = ("moflo", run["best_path"], "train", root / "many")
    one = evaluate_placer(*args, corpus_subsets=1, text_encoder=minilm, max_tuples_per_task=4)
    many = evaluate_placer(*args, corpus_subsets=K, text_encoder=minilm, max_tuples_per_task=4)
    assert one["corpus_subsets"] == 1 and "subset_sd_cm_mean" not in one["overall"]
    assert many["overall"]["subset_sd_cm_mean"] > 0.0
    assert one["overall"]["position_cm_mean"] != many["overall"]["position_cm_mean"]
    with pytest.raises(ValueError, match="holds 3 point subsets"):
        evaluate_placer(*args, corpus_subsets=K + 1, text_encoder=minilm, max_tuples_per_task=4)


def test_a_bad_subset_count_is_refused_before_anything_renders(capsys, tmp_path):
    from moflo.data import main

    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "c"), "--point-subsets", "0"])
    assert "--point-subsets must be at least 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
