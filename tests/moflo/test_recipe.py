"""Training recipes: the shipped one gives every card its settings, as its command line does; clear errors."""

import json
import shlex
from dataclasses import asdict
from pathlib import Path

import pytest

from moflo.recipe import SHIPPED_RECIPE, RecipeError, load_recipe, plan
from moflo.train import parse_args, recipe_from_args

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts" / "moflo"
CARDS = sorted(p for p in ARTIFACTS.glob("*.json") if p.stem != "pointbert")


def _exported(specs):
    """The settings each artifact was exported from: the last run (reflow round) exported under it."""
    out = {}
    for spec in specs:
        out[spec.export_as] = spec
    return out


def _comparable(settings) -> dict:
    d = asdict(settings)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


@pytest.mark.parametrize("card_path", CARDS, ids=lambda p: p.stem)
def test_the_shipped_recipe_gives_every_card_its_settings(card_path):
    card = json.loads(card_path.read_text())
    spec = _exported(plan(load_recipe(SHIPPED_RECIPE)))[card_path.stem]
    recorded = card["training"]["settings"]
    mine = _comparable(spec.settings)
    # Cards written before a setting existed do not record it; it had its default then.
    assert {k: mine[k] for k in recorded} == recorded
    assert {spec.train_file, spec.val_file} == set(card["data"])


@pytest.mark.parametrize("card_path",
                         [ARTIFACTS / "moflo_disambig.json", ARTIFACTS / "n2m_close_drawer_disambig.json"],
                         ids=lambda p: p.stem)
def test_a_cards_command_line_plans_the_same_runs_as_the_recipe(card_path):
    card = json.loads(card_path.read_text())
    argv = shlex.split(card["command"])[3:]  # after "python -m moflo.train"
    from_flags = _exported(plan(recipe_from_args(parse_args(argv))))[card_path.stem]
    from_recipe = _exported(plan(load_recipe(SHIPPED_RECIPE)))[card_path.stem]
    flags, recipe = _comparable(from_flags.settings), _comparable(from_recipe.settings)
    if card_path.stem.startswith(("n2m", "velocity")):  # those commands read the rollouts folder of the day
        flags.pop("rollouts"), recipe.pop("rollouts")
    assert flags == recipe
    assert (from_flags.train_file, from_flags.val_file) == (from_recipe.train_file, from_recipe.val_file)


RECIPE_CARDS = [p for p in CARDS if "--recipe" in json.loads(p.read_text())["command"]]


@pytest.mark.parametrize("card_path", RECIPE_CARDS, ids=lambda p: p.stem)
def test_a_card_trained_from_the_recipe_names_its_own_run(card_path):
    card = json.loads(card_path.read_text())
    argv = shlex.split(card["command"])[3:]
    args = parse_args(argv)
    assert args.recipe == "artifacts/moflo/recipe.yaml" and card["run"] in args.only


def test_the_shipped_moflos_parent_came_from_the_recipes_last_reflow_round():
    card = json.loads((ARTIFACTS / "moflo.json").read_text())
    assert card["command"].endswith("--recipe artifacts/moflo/recipe.yaml --only moflo_handover")
    parent = card["parent"]  # moflo_handover starts from it; its card was written by a flag command
    from_flags = _exported(plan(recipe_from_args(parse_args(shlex.split(parent["command"])[3:]))))["moflo"]
    from_recipe = {s.name: s for s in plan(load_recipe(SHIPPED_RECIPE))}[parent["run"]]
    assert _comparable(from_flags.settings) == _comparable(from_recipe.settings)
    assert parent["sha256"] in card["init_from"]


def test_reflow_rounds_chain_from_the_run_and_export_under_its_name():
    specs = plan(load_recipe(SHIPPED_RECIPE))
    main = [s for s in specs if s.export_as == "moflo"]
    assert [s.name for s in main] == ["moflo", *(f"moflo_reflow{k}" for k in ("", 2, 3, 4)), "moflo_handover"]
    assert [s.init_from for s in main] == [None, "moflo", "moflo_reflow", "moflo_reflow2", "moflo_reflow3",
                                           "moflo_reflow4"]
    assert [s.settings.lr for s in main[1:-1]] == [5e-5, 5e-5, 2e-4, 2e-4]
    assert all(s.settings.reflow and s.settings.lr_min == s.settings.lr / 100 for s in main[1:-1])
    handover = main[-1]  # the shipped MoFlo: the last run exported as moflo, a plain flow run
    assert not handover.settings.reflow and handover.train_file == "main_nav_train.npz"
    disambig = next(s for s in specs if s.name == "moflo_disambig")
    assert disambig.init_from == "moflo" and not disambig.settings.reflow


@pytest.mark.parametrize("text, message", [
    ("runs: []", r"runs: List should have at least 1 item"),
    ("runs: [{name: a, train: t.npz, val: v.npz, settings: {epoch: 3}}]",
     r"runs\.0\.settings: Value error, unknown training settings \['epoch'\]; allowed: \[.*'epochs'"),
    ("runs: [{name: a, train: t.npz, val: v.npz, settings: {epochs: many}}]",
     r"runs\.0\.settings\.epochs: Input should be a valid integer"),
    ("runs: [{name: a, train: t.npz, val: v.npz, reflow: {epochs: [1, 2], lr: [1.0e-4], ema: [0, 0], "
     "anchor_weight: [1, 1]}}]", r"reflow\.lr has 1 values for 2 rounds"),
    ("runs: [{name: a, train: t.npz, val: v.npz}, {name: a, train: t.npz, val: v.npz}]",
     r"runs named more than once: \['a'\]"),
    ("runz: []", r"runz: Extra inputs are not permitted"),
])
def test_bad_recipes_name_the_file_and_the_field(tmp_path, text, message):
    path = tmp_path / "recipe.yaml"
    path.write_text(text)
    with pytest.raises(RecipeError, match=message) as err:
        load_recipe(path)
    assert str(path) in str(err.value)


def test_a_missing_recipe_is_a_clear_error(tmp_path):
    with pytest.raises(RecipeError, match="no training recipe at"):
        load_recipe(tmp_path / "nope.yaml")


def test_a_refining_run_exports_in_place_of_the_run_it_starts_from(tmp_path):
    path = tmp_path / "recipe.yaml"
    path.write_text("runs: [{name: a, train: t.npz, val: v.npz, reflow: {epochs: [1], lr: [1.0e-4], "
                    "ema: [0], anchor_weight: [1]}}, {name: b, init_from: a_reflow, export_as: a, "
                    "train: t.npz, val: v.npz, settings: {random_subset: true}}, "
                    "{name: c, init_from: shipped/a.pt, train: t.npz, val: v.npz}]")
    specs = plan(load_recipe(path))
    assert [(s.name, s.init_from, s.export_as) for s in specs] == [
        ("a", None, "a"), ("a_reflow", "a", "a"), ("b", "a_reflow", "a"), ("c", "shipped/a.pt", "c")]
    assert _exported(specs)["a"].name == "b" and _exported(specs)["a"].settings.random_subset
