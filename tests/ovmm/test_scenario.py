from pathlib import Path

import pytest

from ovmm.scenario import ScenarioError, load_scenario, scenario_from_dict

SCENARIOS = sorted((Path(__file__).parents[2] / "scenarios").glob("*.yaml"))


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenarios_load_and_round_trip(path):
    s = load_scenario(path)
    assert s.name == path.stem
    assert scenario_from_dict(s.to_dict()) == s


def test_overrides_reach_nested_fields(tmp_path):
    s = load_scenario(SCENARIOS[0], ["placer.type=n2m", "episodes=5", "layouts=[1,2]",
                                     "follower.type=teleport", "record.rerun=false"])
    assert s.placer.type == "n2m" and s.episodes == 5 and s.layouts == (1, 2)
    assert s.follower.type == "teleport" and s.record.rerun is False


def _write(tmp_path, text):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    return p


BASE = "tasks: [close_drawer]\nlayouts: [0]\n"


@pytest.mark.parametrize(
    "text, overrides, message",
    [
        (BASE + "placer: {type: moflow}\n", [],
         r"placer.type: unknown value 'moflow'; allowed: \['mobipi', 'moflo'"),
        (BASE, ["placer.type=best"], r"placer.type: unknown value 'best'"),
        (BASE + "episodes: 0\n", [], r"episodes: 0 is out of range \[1, inf\]"),
        (BASE + "episodes: many\n", [], r"episodes: expected an integer"),
        ("tasks: [open_fridge]\nlayouts: [0]\n", [], r"tasks: unknown task 'open_fridge'; valid tasks"),
        ("tasks: [close_drawer]\nlayouts: [12]\n", [], r"layouts: unknown layout 12; valid layouts: \[0, 1"),
        (BASE + "styles: [9]\n", [], r"styles: unknown style 9; valid styles"),
        (BASE + "instruction_pool: test\n", [], r"instruction_pool: unknown value 'test'; allowed"),
        (BASE + "placer: {type: moflo, temperature: 2}\n", [], r"placer: unknown field\(s\) \[.temp"),
        (BASE + "colour: red\n", [], r"unknown field\(s\) \['colour'\]; valid fields"),
        ("layouts: [0]\n", [], r"missing required field 'tasks'"),
        (BASE + "follower: {tolerance_m: -1}\n", [], r"follower.tolerance_m: -1.0 is out of range"),
        (BASE, ["placer.type=n2m", "placer.repair_m=0.2"],
         r"placer: unknown field\(s\) \['repair_m'\] for placer type 'n2m'; valid fields: "
         r"\['type', 'checkpoint', 'num_samples'\]"),
        (BASE, ["placer.type=oracle", "placer.goal_rule=raw"],
         r"placer: unknown field\(s\) \['goal_rule'\] for placer type 'oracle'"),
        (BASE, ["placer.goal_rule=nearest"], r"placer.goal_rule: unknown value 'nearest'; allowed: "
         r"\['backoff', 'raw'\]"),
        (BASE, ["placer.type=regression", "placer.euler_steps=4"],
         r"unknown field\(s\) \['euler_steps'\] for placer type 'regression'"),
        (BASE, ["placer.type=random", "placer.box_half_m=-1"], r"placer.box_half_m: -1.0 is out of range"),
        (BASE, ["placer.point_subsets=0"], r"placer.point_subsets: 0 is out of range \[1, 64\]"),
        (BASE, ["placer.backoff_max_m=3"], r"placer.backoff_max_m: 3.0 is out of range \[0.0, 2.0\]"),
        (BASE, ["placer.checkpoint=/nonexistent.pt"], r"placer.checkpoint: no such file '/nonexistent.pt'"),
        (BASE, ["policy.checkpoint=/nonexistent.pt"], r"policy.checkpoint: no such file"),
        (BASE, ["navigator.type=learned", "navigator.weights=/nonexistent.pt"],
         r"navigator.weights: no such file"),
        (BASE, ["placer.checkpoint=artifacts/policy/bc_transformer.pt"],
         r"placer.checkpoint: 'artifacts/policy/bc_transformer.pt' is not a pose-model checkpoint \(format "
         r"'ovmm-bc-transformer/1'"),
        (BASE, ["placer.type=n2m", "placer.checkpoint=artifacts/moflo/moflo.pt"],
         r"placer.checkpoint: 'artifacts/moflo/moflo.pt' holds a 'moflo' head; placer type 'n2m' needs a "
         r"'n2m' head"),
        (BASE, ["policy.checkpoint=artifacts/moflo/moflo.pt"],
         r"policy.checkpoint: 'artifacts/moflo/moflo.pt' is not a bc-transformer checkpoint"),
        (BASE, ["navigator.type=learned", "navigator.weights=artifacts/moflo/moflo.pt"],
         r"navigator.weights: 'artifacts/moflo/moflo.pt' is not a learned-retriever checkpoint"),
        (BASE, ["navigator.type=clip", "navigator.clip_weights=artifacts/retriever/learned.json"],
         r"navigator.clip_weights: 'artifacts/retriever/learned.json' cannot be read as a torch checkpoint"),
        (BASE, ["navigator.clip_weights=x.pt"],
         r"navigator: unknown field\(s\) \['clip_weights'\] for navigator type 'learned'; valid fields: "
         r"\['type', 'memory_spacing_m', 'memory_headings', 'memory_arm', 'memory_antialias', "
         r"'weights', 'front_weight'\]"),
        (BASE, ["follower.type=teleport", "follower.timeout_s=5"],
         r"follower: unknown field\(s\) \['timeout_s'\] for follower type 'teleport'; "
         r"valid fields: \['type'\]"),
        (BASE, ["follower.timeout_s=-1"], r"follower.timeout_s: -1.0 is out of range \[0.0, 600.0\]"),
        (BASE, ["planner.type=a_star"],
         r"planner.type: unknown value 'a_star'; allowed: \['ompl_rrtconnect'\]"),
        (BASE, ["policy.type=scripted_expert", "policy.checkpoint=x.pt"],
         r"policy: unknown field\(s\) \['checkpoint'\] for policy type 'scripted_expert'"),
        (BASE, ["navigator.type=detector"], r"navigator.type: unknown value 'detector'; allowed: \['clip', "
         r"'learned', 'none', 'semantic'\]"),
        (BASE, ["nonsense"], r"must look like key=value"),
        (BASE, ["planet.type=mars"], r"unknown field 'planet'"),
        ("- just\n- a list\n", [], r"top level must be a mapping"),
        ("tasks: [close_drawer\n", [], r"not valid YAML"),
    ],
)
def test_bad_scenarios_name_file_field_and_allowed_values(tmp_path, monkeypatch, text, overrides, message):
    monkeypatch.chdir(Path(__file__).parents[2])  # the shipped artifacts by their relative paths
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError, match=message) as exc:
        load_scenario(path, overrides)
    assert str(path) in str(exc.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.yaml")


def test_a_run_stored_with_the_flat_placer_section_still_loads():
    from ovmm.scenario import Scenario, scenario_from_dict

    stored = Scenario(name="old", tasks=("close_drawer",), layouts=(0,)).to_dict()
    stored["placer"] = {"type": "n2m", "checkpoint": None, "euler_steps": 1, "repair_m": 0.0}
    assert scenario_from_dict(stored).placer.type == "n2m"
    stored["placer"]["repair_m"] = 0.3  # a setting that meant something is not dropped silently
    with pytest.raises(ScenarioError, match=r"unknown field\(s\) \['repair_m'\] for placer type 'n2m'"):
        scenario_from_dict(stored)


def test_switching_the_placer_type_drops_the_old_types_settings(tmp_path):
    path = _write(tmp_path, BASE + "placer: {type: moflo, point_subsets: 4, goal_rule: raw}\n")
    s = load_scenario(path, ["placer.type=n2m"])
    assert s.placer.type == "n2m" and s.placer.num_samples == 100
    assert load_scenario(path, ["placer.num_samples=7", "placer.type=n2m"]).placer.num_samples == 7
    with pytest.raises(ScenarioError, match=r"unknown field\(s\) \['repair_m'\] for placer type 'n2m'"):
        load_scenario(path, ["placer.type=n2m", "placer.repair_m=0.1"])
    assert load_scenario(path, ["placer.type=moflo"]).placer.point_subsets == 4  # same type: kept


def test_a_run_stored_before_memory_antialias_keeps_multisampled_tours(tmp_path):
    from ovmm.scenario import Scenario

    stored = Scenario(name="old", tasks=("close_drawer",), layouts=(0,)).to_dict()
    assert stored["navigator"]["memory_antialias"] is False  # the default for new scenarios
    del stored["navigator"]["memory_antialias"]
    assert scenario_from_dict(stored).navigator.memory_antialias is True
    path = _write(tmp_path, BASE)
    assert load_scenario(path).navigator.memory_antialias is False


def test_a_run_stored_before_oblique_weight_scores_every_front_view_alike(tmp_path):
    from nav.settings import SemanticNavigatorSettings
    from ovmm.scenario import Scenario

    stored = Scenario(name="old", tasks=("close_drawer",), layouts=(0,),
                      navigator=SemanticNavigatorSettings()).to_dict()
    assert stored["navigator"]["oblique_weight"] == 0.75  # the default for new scenarios
    del stored["navigator"]["oblique_weight"]
    assert scenario_from_dict(stored).navigator.oblique_weight == 0.0
    with pytest.raises(ScenarioError, match=r"navigator.oblique_weight.*1.5"):
        load_scenario(_write(tmp_path, BASE), ["navigator.type=semantic", "navigator.oblique_weight=1.5"])


def test_the_default_navigator_reads_pixels_only(tmp_path):
    from nav.settings import LearnedNavigatorSettings
    from ovmm.scenario import Scenario

    assert load_scenario(_write(tmp_path, BASE)).navigator == LearnedNavigatorSettings()
    assert Scenario(name="s", tasks=("close_drawer",), layouts=(0,)).navigator == LearnedNavigatorSettings()
    assert load_scenario(_write(tmp_path, BASE), ["navigator.type=semantic"]).navigator.type == "semantic"


def test_a_learned_run_stored_before_front_weight_scores_by_the_cosine_alone(tmp_path):
    from ovmm.scenario import Scenario

    stored = Scenario(name="old", tasks=("close_drawer",), layouts=(0,)).to_dict()
    stored["navigator"] = {k: v for k, v in stored["navigator"].items()
                           if k.startswith("memory_")} | {"type": "learned"}
    assert scenario_from_dict(stored).navigator.front_weight == 0.0
    with pytest.raises(ScenarioError, match=r"navigator.front_weight.*2\.5"):
        load_scenario(_write(tmp_path, BASE), ["navigator.type=learned", "navigator.front_weight=2.5"])


def test_a_run_stored_before_policy_language_acts_under_the_raw_instruction(tmp_path):
    from ovmm.scenario import Scenario

    stored = Scenario(name="old", tasks=("close_drawer",), layouts=(0,)).to_dict()
    assert stored["policy"]["language"] == "nearest_training"
    del stored["policy"]["language"]
    assert scenario_from_dict(stored).policy.language == "raw"
    with pytest.raises(ScenarioError, match=r"policy.language.*nearest_training.*raw"):
        load_scenario(_write(tmp_path, BASE), ["policy.language=exact"])


def test_a_run_stored_with_flat_stage_sections_still_loads():
    """Before settings were typed per type, every stage kept one flat section (all fields)."""
    from ovmm.scenario import Scenario

    stored = Scenario(name="old", tasks=("close_drawer",), layouts=(0,)).to_dict()
    stored["navigator"] = {"type": "none", "memory_spacing_m": 0.5, "memory_headings": 8,
                           "memory_arm": "stowed", "clip_weights": None, "weights": None}
    stored["follower"] = {"type": "teleport", "tolerance_m": 0.02, "tolerance_rad": 0.0349,
                          "timeout_s": 30.0}
    stored["policy"] = {"type": "scripted_expert", "checkpoint": None}
    s = scenario_from_dict(stored)
    assert (s.navigator.type, s.follower.type, s.policy.type) == ("none", "teleport", "scripted_expert")
    assert scenario_from_dict(s.to_dict()) == s


def test_every_stage_section_loads_its_types_own_settings(tmp_path):
    from manip.settings import BCTransformerSettings
    from nav.settings import LearnedNavigatorSettings, PoseTrackingFollowerSettings, TeleportFollowerSettings

    path = _write(tmp_path, BASE + "navigator: {type: learned, memory_headings: 4}\n"
                  "follower: {type: pose_tracking, timeout_s: 12}\n")
    s = load_scenario(path)
    assert s.navigator == LearnedNavigatorSettings(memory_headings=4)
    assert s.follower == PoseTrackingFollowerSettings(timeout_s=12.0)
    assert s.policy == BCTransformerSettings()
    # A type switch drops the old type's settings, as for placers.
    assert load_scenario(path, ["follower.type=teleport"]).follower == TeleportFollowerSettings()
    assert load_scenario(path, ["navigator.type=none"]).navigator.kwargs() == {}


def test_the_settings_registries_and_the_component_registries_agree():
    from manip.policies import POLICIES
    from manip.settings import POLICY_SETTINGS
    from nav.follower import FOLLOWERS
    from nav.planner import PLANNERS
    from nav.retrieval import RETRIEVERS
    from nav.settings import (
        FOLLOWER_SETTINGS,
        MEMORY_ARM_POSTURES,
        NAVIGATOR_SETTINGS,
        PLANNER_SETTINGS,
    )
    from ovmm.world.env import ARM_POSTURES

    assert set(NAVIGATOR_SETTINGS) == {*RETRIEVERS, "none"}
    assert set(PLANNER_SETTINGS) == set(PLANNERS)
    assert set(FOLLOWER_SETTINGS) == set(FOLLOWERS)
    assert set(POLICY_SETTINGS) == set(POLICIES)
    assert MEMORY_ARM_POSTURES == ARM_POSTURES


def test_a_new_follower_is_one_class_and_its_registration(tmp_path):
    from dataclasses import dataclass
    from typing import ClassVar

    from nav.follower import FOLLOWERS, TeleportFollower, make_follower, register_follower
    from nav.settings import FOLLOWER_SETTINGS, FollowerSettings

    @dataclass(frozen=True)
    class HopSettings(FollowerSettings):
        type: str = "test_hop"
        hops: int = 3
        RANGES: ClassVar = {"hops": (1, 10)}

    @register_follower("test_hop", settings=HopSettings)
    class HopFollower(TeleportFollower):
        pass

    try:
        path = _write(tmp_path, BASE + "follower: {type: test_hop, hops: 5}\n")
        s = load_scenario(path)
        assert s.follower == HopSettings(hops=5)
        assert isinstance(make_follower(s.follower), HopFollower)
        with pytest.raises(ScenarioError, match=r"follower.hops: 11 is out of range \[1, 10\]"):
            load_scenario(path, ["follower.hops=11"])
    finally:
        FOLLOWERS.pop("test_hop")
        FOLLOWER_SETTINGS.pop("test_hop")
