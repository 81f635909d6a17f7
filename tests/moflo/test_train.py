"""A tiny training run (loss goes down, resumes from its checkpoint), fp16 export and evaluate_placer."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from moflo.checkpoint import export_fp16, load_pose_model
from moflo.corpus import save_corpus
from moflo.data import render_corpus
from moflo.evaluate import evaluate_placer
from moflo.model import PoseModel
from moflo.placer import make_placer
from moflo.pointbert import PointBertEncoder, save_pointbert
from moflo.recipe import Recipe, RecipeError, RunRecipe
from moflo.train import WeightAverage, execute, main, per_round, train
from moflo.train_settings import TrainSettings


@pytest.fixture(scope="module")
def corpus_dir(tiny_config, minilm, tmp_path_factory):
    # minilm first: importing transformers (triton) after the renderer's GL context segfaults.
    root = tmp_path_factory.mktemp("corpus")
    arrays = render_corpus(
        ("close_drawer", "close_drawer_disambig"),
        (0,),
        (0,),
        2,
        seed=1,
        num_points=tiny_config.visual.num_points,
        exact_view=True,
    )
    for name in ("main_train", "main_val"):
        save_corpus(root / f"{name}.npz", arrays, {"split": name})
    save_pointbert(PointBertEncoder(tiny_config.visual), root / "pointbert.pt")
    return root


def _log(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


class Interrupt(Exception):
    pass


def _stop_after_epoch_1(line):
    """A ``log`` that kills a training once its second epoch is logged (a run cut mid-way)."""
    if line.startswith("epoch=1 "):
        raise Interrupt


def test_tiny_training_lowers_loss_and_resumes(corpus_dir, tiny_config, tmp_path):
    settings = TrainSettings(epochs=4, batch=16, lr=3e-3, lr_min=3e-4, seed=0)
    args = (corpus_dir / "main_train.npz", corpus_dir / "main_val.npz")
    full = train(
        *args, tmp_path / "full", tiny_config, settings, corpus_dir / "pointbert.pt", log=lambda s: None
    )
    rows = _log(tmp_path / "full" / "log.jsonl")
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]
    assert (tmp_path / "full" / "best.pt").is_file() and load_pose_model(full["best_path"]).kind == "moflo"

    with pytest.raises(Interrupt):
        train(*args, tmp_path / "cut", tiny_config, settings, corpus_dir / "pointbert.pt",
              log=_stop_after_epoch_1)
    lines = []
    resumed = train(
        *args, tmp_path / "cut", tiny_config, settings, corpus_dir / "pointbert.pt", log=lines.append
    )
    assert lines[0].startswith("resumed") and "epoch 2" in lines[0]
    cut_rows = _log(tmp_path / "cut" / "log.jsonl")
    assert [r["epoch"] for r in cut_rows] == [0, 1, 2, 3]
    assert np.allclose([r["train_loss"] for r in cut_rows], [r["train_loss"] for r in rows], rtol=1e-4)
    assert resumed["best"]["epoch"] == full["best"]["epoch"]
    # a run written before a setting existed resumes where this run keeps that setting's default
    state = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    del state["settings"]["reflow_path_points"]
    torch.save(state, tmp_path / "cut" / "last.pt")
    lines = []
    train(*args, tmp_path / "cut", tiny_config, settings, corpus_dir / "pointbert.pt", log=lines.append)
    assert lines[0].startswith("resumed")
    with pytest.raises(ValueError, match="other settings"):
        train(
            *args,
            tmp_path / "cut",
            tiny_config,
            TrainSettings(epochs=4, batch=8),
            corpus_dir / "pointbert.pt",
        )


def test_export_and_evaluate_placer(corpus_dir, tiny_config, tmp_path, minilm):
    run = tmp_path / "run"
    train(
        corpus_dir / "main_train.npz",
        corpus_dir / "main_val.npz",
        run,
        tiny_config,
        TrainSettings(epochs=1, batch=16, seed=0),
        corpus_dir / "pointbert.pt",
        log=lambda s: None,
    )
    card = export_fp16(run / "best.pt", tmp_path / "m.pt", {"command": "test"})
    assert card["dtype"] == "float16" and (tmp_path / "m.json").is_file()
    make_placer("moflo", checkpoint=tmp_path / "m.pt")  # loads through the placer
    res = evaluate_placer(
        "moflo",
        tmp_path / "m.pt",
        "train",
        corpus_dir,
        tmp_path / "r.json",
        max_tuples_per_task=6,
        text_encoder=minilm,
    )
    assert json.loads((tmp_path / "r.json").read_text())["placer"] == "moflo"
    drawer = res["per_task"]["close_drawer"]
    assert drawer["n"] == 6 and "euler_1_vs_10_cm_mean" in drawer
    assert np.isfinite(drawer["position_cm_mean"]) and drawer["within_5cm_5deg"] in {k / 6 for k in range(7)}
    assert drawer["share_in_policy_basin"] is None and "no measured success basin" in res["basin_source"]
    dis = res["per_task"]["close_drawer_disambig"]
    assert 0.0 <= dis["nearer_named_from_any"] <= 1.0
    oracle = evaluate_placer("oracle", None, "train", corpus_dir, max_tuples_per_task=4)
    assert oracle["overall"]["position_cm_mean"] < 1e-6
    assert oracle["per_task"]["close_drawer_disambig"]["nearer_named_from_any"] == 1.0


def _rollouts_file(corpus_dir, path):
    """Hand-made rollouts of the corpus's scenes: per key two successes near the oracle and one failure;
    the first key's oracle rollout fails."""
    from moflo.corpus import PlacementData

    a = PlacementData.load(corpus_dir / "main_train.npz").arrays
    keys = sorted({(str(a["obs_task"][o]), int(a["obs_layout"][o]), str(t))
                   for o, t in zip(a["tuple_obs"], a["tuple_target"], strict=True)})
    rows = []
    for i, (task, layout, target) in enumerate(keys):
        x1 = a["tuple_x1_xyh"][(a["tuple_target"] == target) & (a["obs_task"][a["tuple_obs"]] == task)][0]
        for k, (dx, ok) in enumerate([(0.0, i != 0), (0.05, True), (0.4, False)]):
            pose = {"x_m": float(x1[0] + dx), "y_m": float(x1[1]), "heading_rad": float(x1[2])}
            rows.append({"task": task, "layout": layout, "target": target, "offset_index": k,
                         "box": "oracle" if k == 0 else "wide", "pose": pose, "success": ok})
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return keys, rows


def test_rollouts_set_weights_n2m_successes_and_scorer_labels(corpus_dir, tiny_config, tmp_path):
    import torch

    from moflo.batches import load_token_set, rollout_batch
    from moflo.model import PoseModel
    from moflo.pose import decode_relative

    keys, rows = _rollouts_file(corpus_dir, tmp_path / "r.jsonl")
    model = PoseModel(tiny_config)
    flow = load_token_set(corpus_dir / "main_train.npz", model,
                          TrainSettings(rollouts=(str(tmp_path / "r.jsonl"),)), tmp_path / "cache.npz")
    failing = keys[0]
    is_failing = (flow.task == failing[0]) & np.array(
        [t == failing[2] for t in np.load(corpus_dir / "main_train.npz")["tuple_target"]])
    w = flow.weight.numpy()
    assert np.allclose(w[is_failing], 0.3) and np.allclose(w[~is_failing], 1.0)
    assert flow.weights_info["failure_weighted_tuples"] == int(is_failing.sum()) > 0
    gen = torch.Generator().manual_seed(0)
    n2m_settings = TrainSettings(head_kind="n2m", use_language=False, rollouts=(str(tmp_path / "r.jsonl"),))
    n2m = load_token_set(corpus_dir / "main_train.npz", PoseModel(tiny_config.with_head("n2m")), n2m_settings,
                         tmp_path / "cache_n2m.npz")
    idx = torch.arange(len(n2m))
    poses, _ = rollout_batch(n2m, idx, n2m_settings, gen)
    x0w = np.load(corpus_dir / "main_train.npz")["obs_x0_xyh"][n2m.obs.numpy()]
    world = np.stack([decode_relative(x0w[i], poses[i : i + 1].numpy().astype(np.float64), n2m.scale_m)[0]
                      for i in range(len(idx))])
    succ = np.array([[r["pose"]["x_m"], r["pose"]["y_m"]] for r in rows if r["success"]])
    # every drawn pose is one of the successful rollout starts
    assert np.abs(world[:, None, :2] - succ[None]).sum(-1).min(1).max() < 1e-4
    sc_settings = TrainSettings(head_kind="score_only", rollouts=(str(tmp_path / "r.jsonl"),))
    scorer = load_token_set(corpus_dir / "main_train.npz", PoseModel(tiny_config.with_head("score_only")),
                            sc_settings, tmp_path / "cache_scorer.npz")
    poses, labels = rollout_batch(scorer, torch.arange(len(scorer)), sc_settings, gen)
    assert 0.2 < float(labels.mean()) < 0.8  # successes and failures half and half
    x0w = np.load(corpus_dir / "main_train.npz")["obs_x0_xyh"][scorer.obs.numpy()]
    outcome = {(r["task"], round(r["pose"]["x_m"], 4), round(r["pose"]["y_m"], 4)): r["success"]
               for r in rows}
    for i in range(0, len(labels), 7):
        w = decode_relative(x0w[i], poses[i : i + 1].numpy().astype(np.float64), scorer.scale_m)[0]
        assert outcome[(scorer.task[i], round(float(w[0]), 4), round(float(w[1]), 4))] == bool(labels[i])
    for settings in (n2m_settings, sc_settings):
        summary = train(corpus_dir / "main_train.npz", corpus_dir / "main_val.npz",
                        tmp_path / settings.head_kind, tiny_config,
                        TrainSettings(**{**settings.__dict__, "epochs": 1, "batch": 16}),
                        corpus_dir / "pointbert.pt", log=lambda s: None)
        assert summary["rollouts"]["per_task"] and np.isfinite(summary["best"]["score"])


def test_reflow_straightens_a_warm_start_and_needs_one(corpus_dir, tiny_config, tmp_path):
    args = (corpus_dir / "main_train.npz", corpus_dir / "main_val.npz")
    with pytest.raises(ValueError, match="init_from"):
        train(*args, tmp_path / "no", tiny_config, TrainSettings(epochs=1, reflow=True),
              corpus_dir / "pointbert.pt")
    first = train(*args, tmp_path / "flow", tiny_config, TrainSettings(epochs=2, batch=16, lr=3e-3, seed=0),
                  corpus_dir / "pointbert.pt", log=lambda s: None)
    straight = train(*args, tmp_path / "reflow", tiny_config,
                     TrainSettings(epochs=12, batch=16, lr=2e-3, lr_min=1e-4, weight_decay=0.0, seed=0,
                                   reflow=True),
                     init_from=first["best_path"], log=lambda s: None)
    before = _log(tmp_path / "flow" / "log.jsonl")[first["best"]["epoch"]]["val_euler_1_vs_10_cm"]
    assert straight["best"]["val_euler_1_vs_10_cm"] < 0.5 * before
    # a warm start may change the training-only source noise, nothing else
    noisy = replace(tiny_config, head=replace(tiny_config.head, source_noise_m=0.3))
    train(*args, tmp_path / "noisy", noisy, TrainSettings(epochs=1, batch=16, seed=0),
          init_from=first["best_path"], log=lambda s: None)
    wider = replace(tiny_config, head=replace(tiny_config.head, d_model=64))
    with pytest.raises(ValueError, match="head.d_model"):
        train(*args, tmp_path / "wide", wider, TrainSettings(epochs=1, batch=16, seed=0),
              init_from=first["best_path"], log=lambda s: None)


def test_measured_basin_reads_the_shipped_basins_in_the_oracle_frame():
    from moflo.evaluate import DEFAULT_BASIN_DIR, MeasuredBasin
    from ovmm.world.kitchen import build_kitchen
    from ovmm.world.tasks import get_task

    basin = MeasuredBasin(DEFAULT_BASIN_DIR)
    assert "close_drawer layouts 0,1,2,3,4" in basin.source
    kitchen = build_kitchen(3, 0)
    task = get_task("close_drawer", kitchen)
    fixture = task.candidates()[0]
    oracle = task.oracle_pose(fixture, "slide")
    assert basin("close_drawer", 3, fixture.name, oracle)  # the oracle cell succeeded when measured
    assert basin("close_drawer_disambig", 3, fixture.name, oracle)  # drawers share close_drawer's basin
    far = type(oracle)(oracle.x_m + 3.0, oracle.y_m, oracle.heading_rad)
    turned = type(oracle)(oracle.x_m, oracle.y_m, oracle.heading_rad + 0.8)
    assert not basin("close_drawer", 3, fixture.name, far)
    assert not basin("close_drawer", 3, fixture.name, turned)
    with pytest.raises(KeyError, match="measured"):
        basin("no_such_task", 3, fixture.name, oracle)


def test_weight_average_follows_the_trained_weights(tiny_config):
    model = PoseModel(tiny_config)
    avg = WeightAverage(model, decay=0.9)
    assert all(torch.equal(a, p) for a, p in zip(avg.model.parameters(), model.parameters(), strict=True))
    with torch.no_grad():
        before = [p.clone() for p in model.parameters()]
        for p in model.parameters():
            p.add_(1.0)
    for _ in range(100):  # warmed up, then d = 0.9 per step
        avg.update()
    for a, b, p in zip(avg.model.parameters(), before, model.parameters(), strict=True):
        if p.requires_grad:  # trained weights are averaged; frozen ones (the encoder) stay as made
            assert torch.allclose(a, p, atol=1e-3) and not torch.allclose(a, b)
        else:
            assert torch.equal(a, b)
    assert not any(a.requires_grad for a in avg.model.parameters())
    copy = WeightAverage(PoseModel(tiny_config), decay=0.9)
    copy.load_state_dict(avg.state_dict())
    pairs = zip(copy.model.parameters(), avg.model.parameters(), strict=True)
    assert copy.steps == 100 and all(torch.equal(a, b) for a, b in pairs)


def test_a_run_with_a_weight_average_selects_it_and_resumes_it(corpus_dir, tiny_config, tmp_path):
    settings = TrainSettings(epochs=3, batch=16, lr=3e-3, lr_min=3e-4, seed=0, ema_decay=0.95)
    args = (corpus_dir / "main_train.npz", corpus_dir / "main_val.npz")
    pointbert = corpus_dir / "pointbert.pt"
    full = train(*args, tmp_path / "full", tiny_config, settings, pointbert, log=lambda s: None)
    state = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    best = load_pose_model(full["best_path"])
    if full["best"]["epoch"] == 2:  # best.pt holds the average, not the raw weights
        for k, v in best.state_dict().items():
            assert torch.allclose(v, state["ema"]["model"][k], atol=1e-3)  # fp32 round trip
    raw = {k: v for k, v in state["model"].items() if v.is_floating_point()}
    assert any(not torch.allclose(raw[k], state["ema"]["model"][k]) for k in raw)

    with pytest.raises(Interrupt):
        train(*args, tmp_path / "cut", tiny_config, settings, pointbert, log=_stop_after_epoch_1)
    train(*args, tmp_path / "cut", tiny_config, settings, pointbert, log=lambda s: None)
    a, b = _log(tmp_path / "full" / "log.jsonl"), _log(tmp_path / "cut" / "log.jsonl")
    assert np.allclose([r["val_position_cm"] for r in a], [r["val_position_cm"] for r in b], rtol=1e-4)
    with pytest.raises(ValueError, match="ema_decay"):
        train(*args, tmp_path / "bad", tiny_config, replace(settings, ema_decay=1.0), pointbert)


def test_per_round_reflow_options_repeat_their_last_value_and_reject_extras(capsys):
    assert [per_round((5e-5, 6e-4), k) for k in (1, 2, 3)] == [5e-5, 6e-4, 6e-4]
    with pytest.raises(SystemExit):
        main(["--what", "moflo", "--reflow", "--reflow-rounds", "1", "--lr-reflow", "1e-4", "2e-4"])
    assert "--lr-reflow gives 2 values for 1 reflow rounds" in capsys.readouterr().err


def test_only_names_runs_of_the_recipe_whose_warm_start_is_trained(tmp_path):
    recipe = Recipe(data=str(tmp_path), runs_dir=str(tmp_path / "runs"), artifacts=str(tmp_path / "art"),
                    rollouts=[], runs=[RunRecipe(name="a", train="t.npz", val="v.npz"),
                                       RunRecipe(name="b", train="t.npz", val="v.npz", init_from="a")])
    unknown = r"--only \['c'\]: not runs of this recipe; its runs are \['a', 'b'\]"
    with pytest.raises(RecipeError, match=unknown):
        execute(recipe, "cmd", only=["c"])
    missing = r"run b starts from a's .*best.pt, which is not there: train a first"
    with pytest.raises(RecipeError, match=missing):
        execute(recipe, "cmd", only=["b"])


def test_only_needs_the_rollout_files_of_the_runs_it_trains(tmp_path):
    missing = tmp_path / "policy_v2.jsonl"
    recipe = Recipe(data=str(tmp_path), runs_dir=str(tmp_path / "runs"), artifacts=str(tmp_path / "art"),
                    rollouts=[], runs=[RunRecipe(name="a", train="t.npz", val="v.npz"),
                                       RunRecipe(name="b", train="t.npz", val="v.npz",
                                                 settings={"rollouts": [str(missing)]})])
    with pytest.raises(FileNotFoundError, match="policy_v2.jsonl not found"):
        execute(recipe, "cmd", only=["b"])
    with pytest.raises(FileNotFoundError) as err:  # a trains (and stops at its absent corpus)
        execute(recipe, "cmd", only=["a"], log=lambda s: None)
    assert "policy_v2" not in str(err.value) and "t.npz" in str(err.value)
