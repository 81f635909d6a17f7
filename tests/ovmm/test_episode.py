import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ovmm.cli import main
from ovmm.metrics import rate
from ovmm.records import RunDirError, read_records, without_timings
from ovmm.replay import replay_exact, replay_with
from ovmm.runner import run_scenario
from ovmm.scenario import ScenarioError, load_scenario
from ovmm.viz import recorded_entities
from ovmm.world.camera import MIN_VISIBLE_PIXEL_SHARE

ROOT = Path(__file__).parents[2]

FAST = """
name: fast
tasks: [close_drawer, turn_on_stove]
layouts: [0]
episodes: 2
seed: 7
navigator: {type: none}
start: {type: view_pose, jitter_m: 0.1, jitter_rad: 0.1}
placer: {type: oracle}
follower: {type: teleport}
policy: {type: scripted_expert}
"""


@pytest.fixture(scope="module", autouse=True)
def _cache(tmp_path_factory):
    old = os.environ.get("OVMM_CACHE")
    os.environ["OVMM_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield
    if old is None:
        os.environ.pop("OVMM_CACHE", None)
    else:
        os.environ["OVMM_CACHE"] = old


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "smoke"
    scenario = load_scenario(ROOT / "scenarios" / "smoke.yaml")
    run_scenario(scenario, out, progress=False)
    return out


def test_smoke_run_end_to_end(smoke_run):
    summary = json.loads((smoke_run / "summary.json").read_text())
    assert summary["episodes"] == 2
    task = summary["tasks"]["close_drawer_disambig_three"]
    nav_wins = sum(r["nav_success"] for r in read_records(smoke_run))
    assert task["nav"] == rate(nav_wins, 2)  # the count of the records, with its Wilson interval
    records = read_records(smoke_run)
    for r in records:
        assert {"nav", "place"} <= set(r["stages"])
        assert r["stages"]["nav"]["type"] == "semantic"
        assert r["first_failed_stage"] in (None, "nav", "place", "plan", "follow", "manip", "sim")
        reached = r["stages"].get("follow", {}).get("status") == "reached"
        visible = r["stages"]["nav"].get("target_visible_at_reached_pose", False)
        assert r["placement_reachable"] == (r["stages"].get("plan", {}).get("status") == "exact")
        assert r["nav_success"] == (r["placement_reachable"] and reached and visible)
        assert isinstance(r["retrieval_success"], bool)  # the semantic navigator ran
    # two targets, one scene (every drawer open): one view memory serves both
    memories = list((Path(os.environ["OVMM_CACHE"]) / "memory").iterdir())
    assert len({r["target"] for r in records}) == 2 and len(memories) == 1
    # the ground-truth navigator, the reachability placer and the expert solve the smoke episodes
    assert sum(r["manip_success"] for r in records) >= 1
    rows = (smoke_run / "results.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("episode,seed,task")
    versions = json.loads((smoke_run / "versions.json").read_text())
    assert versions["packages"]["mujoco"] == "3.9.0"


def test_rerun_recording_holds_the_episode(smoke_run):
    entities = recorded_entities(smoke_run / "episodes" / "0000" / "episode.rrd")
    for e in ("/ego/query/rgb", "/ego/query/depth", "/world/cloud/query", "/nav/retrieved_view",
              "/world/poses/query", "/world/poses/predicted", "/world/paths/to_target", "/world/trajectory",
              "/outcome"):
        assert e in entities


def test_replay_is_identical(smoke_run):
    for i in (0, 1):
        report = replay_exact(smoke_run / "episodes" / f"{i:04d}")
        assert report.identical, report.to_dict()


def test_replay_with_another_placer_starts_from_the_same_observation(smoke_run):
    ep = smoke_run / "episodes" / "0000"
    result = replay_with(ep, ["placer.type=oracle"])
    original = json.loads((ep / "record.json").read_text())
    assert result["replayed"]["placer"] == "oracle"
    assert result["record"]["stages"]["place"]["current_pose"] == original["stages"]["place"]["current_pose"]
    oracle = result["record"]["stages"]["place"]["oracle_pose"]
    assert result["replayed"]["predicted_pose"] == oracle


def test_two_workers_give_the_same_records_as_one(tmp_path):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST)
    scenario = load_scenario(path)
    one = run_scenario(scenario, tmp_path / "one", workers=1, progress=False)
    two = run_scenario(scenario, tmp_path / "two", workers=2, progress=False)
    a, b = read_records(one), read_records(two)
    assert len(a) == 4
    assert [without_timings(r) for r in a] == [without_timings(r) for r in b]
    assert sum(r["manip_success"] for r in a) >= 3  # oracle placement + expert


def test_resume_after_sigkill_loses_and_duplicates_nothing(tmp_path):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST.replace("episodes: 2", "episodes: 3"))
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "ovmm.cli", "run", str(path), "--out", str(run_dir),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline:
        done = list((run_dir / "episodes").glob("[0-9]*/record.json")) if run_dir.exists() else []
        if len(done) >= 2:
            break
        if proc.poll() is not None:
            pytest.fail("the run finished before it could be killed")
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished_before = len(list((run_dir / "episodes").glob("[0-9]*/record.json")))
    assert 2 <= finished_before < 6
    run_scenario(load_scenario(path), run_dir, progress=False)
    records = read_records(run_dir)
    assert [r["episode"] for r in records] == list(range(6))
    fresh = read_records(run_scenario(load_scenario(path), tmp_path / "fresh", progress=False))
    assert [without_timings(r) for r in records] == [without_timings(r) for r in fresh]
    assert not [d for d in (run_dir / "episodes").iterdir() if d.name.startswith(".")]


def test_a_run_directory_refuses_another_scenario(tmp_path):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST.replace("episodes: 2", "episodes: 1").replace("[close_drawer, turn_on_stove]",
                                                                        "[turn_on_stove]"))
    run_scenario(load_scenario(path), tmp_path / "run", progress=False)
    with pytest.raises(RunDirError, match="different scenario"):
        run_scenario(load_scenario(path, ["placer.type=random"]), tmp_path / "run", progress=False)


def test_cli_reports_bad_scenarios_with_exit_code_2(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("tasks: [close_drawer]\nlayouts: [0]\nplacer: {type: moflow}\n")
    assert main(["run", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "placer.type" in err and "'moflo'" in err


def test_report_lays_runs_side_by_side(smoke_run, tmp_path, capsys):
    assert main(["report", str(smoke_run), "--out", str(tmp_path)]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "close_drawer_disambig_three" in md and "reachability" in md and "Wilson" in md
    for stem in ("report", "stages", "placements", "kitchen_reachability"):  # raster and vector
        assert (tmp_path / f"{stem}.png").stat().st_size > 0
        assert (tmp_path / f"{stem}.svg").read_text().lstrip().startswith("<?xml")
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["reachability"]["summary"]["episodes"] == 2
    placed = data["reachability"]["placements"]
    assert len(placed) == 2 and {"forward_m", "left_m", "heading_rad", "manip_success"} <= set(placed[0])
    poses = data["reachability"]["episode_poses"]  # the kitchen figure's world-frame poses
    assert {"start", "query", "predicted", "oracle", "initial_joints"} <= set(poses[0])
    first = json.loads(sorted((smoke_run / "episodes").glob("*/record.json"))[0].read_text())
    assert poses[0]["predicted"] == first["stages"]["place"]["predicted_pose"]


def test_kitchen_figure_names_and_empty_runs(tmp_path):
    from ovmm.report import kitchen_chart, kitchen_file_stem

    assert kitchen_file_stem("moflo [learned]") == "kitchen_moflo_learned"
    assert kitchen_file_stem("n2m (t1nav_n2m)") == "kitchen_n2m_t1nav_n2m"
    unplaced = {"task": "close_drawer", "layout": 0, "style": 0, "predicted": None, "oracle": None}
    assert kitchen_chart("x", [unplaced], tmp_path / "k.png") is False
    assert not (tmp_path / "k.png").exists()


def test_ray_executor_gives_the_same_records(tmp_path):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST.replace("[close_drawer, turn_on_stove]", "[turn_on_stove]"))
    scenario = load_scenario(path)
    local = read_records(run_scenario(scenario, tmp_path / "local", workers=1, progress=False))
    on_ray = read_records(run_scenario(scenario, tmp_path / "ray", workers=2, executor="ray", progress=False))
    assert [without_timings(r) for r in local] == [without_timings(r) for r in on_ray]


def test_unknown_executor_lists_valid_ones(tmp_path):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST)
    with pytest.raises(ValueError, match=r"valid executors: \['local', 'ray'\]"):
        run_scenario(load_scenario(path), tmp_path / "x", executor="dask")


@pytest.fixture
def into_the_counter():
    """A test-only placer in one definition plus its registration, as docs/adding_a_placer.md shows.

    It stands ``inset_m`` behind the target fixture's front face, facing it: the base in the counter.
    """
    import dataclasses

    from moflo.placer import PLACERS, Placement, Placer, register_placer
    from moflo.settings import PLACER_SETTINGS, PlacerSettings
    from ovmm.world.geometry import BasePose

    @dataclasses.dataclass(frozen=True)
    class IntoTheCounterSettings(PlacerSettings):
        type: str = "into_the_counter"
        inset_m: float = 0.0
        RANGES = {"inset_m": (0.0, 0.5)}

    @register_placer("into_the_counter", settings=IntoTheCounterSettings)
    class IntoTheCounter(Placer):
        PRIVILEGED = ("target_fixture",)

        def __init__(self, seed: int = 0, inset_m: float = 0.0):
            super().__init__(seed)
            self.inset_m = inset_m

        def place(self, observation, instruction, current_pose, context):
            f = context.fixture()
            h = f.facing_heading_rad
            x, y = f.front_xy_m
            return Placement(BasePose(x + self.inset_m * math.cos(h), y + self.inset_m * math.sin(h), h),
                             self.name, info={"inset_m": self.inset_m})

    yield "into_the_counter"
    PLACERS.pop("into_the_counter")
    PLACER_SETTINGS.pop("into_the_counter")


def test_an_unreachable_placement_is_never_a_navigation_success(tmp_path, into_the_counter):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST.replace("turn_on_stove", "close_single_door").replace("episodes: 2", "episodes: 1")
                    .replace("type: oracle", f"type: {into_the_counter}, inset_m: 0.1"))
    with pytest.raises(ScenarioError, match=r"placer.inset_m: 0.9 is out of range \[0.0, 0.5\]"):
        load_scenario(path, ["placer.inset_m=0.9"])
    run = run_scenario(load_scenario(path), tmp_path / "run", progress=False)
    records = read_records(run)
    assert len(records) == 2
    for r in records:
        assert r["placer"] == into_the_counter and r["stages"]["place"]["info"] == {"inset_m": 0.1}
        assert r["first_failed_stage"] == "plan"
        assert r["placement_reachable"] is False and r["nav_success"] is False and not r["manip_success"]
        assert r["retrieval_success"] is None  # no navigator ran
        # the robot stayed at its start, which sees the target: the old rule counted that a success
        assert r["stages"]["nav"]["target_visible_at_reached_pose"] is True
        cf = r["stages"]["nav"]["counterfactual_at_predicted_pose"]
        assert set(cf) == {"target_visible", "target_pixel_share", "note"}
        assert cf["target_visible"] == (cf["target_pixel_share"] >= MIN_VISIBLE_PIXEL_SHARE)
    summary = json.loads((run / "summary.json").read_text())
    for task in summary["tasks"].values():
        assert task["nav"]["successes"] == 0 and task["reachable"]["successes"] == 0
        assert task["retrieval"]["trials"] == 0
    # the counterfactual render left nothing behind: the episode replays exactly
    for i in range(2):
        assert replay_exact(run / "episodes" / f"{i:04d}").identical


def test_report_pairs_runs_of_the_same_episodes(tmp_path, capsys):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST.replace("[close_drawer, turn_on_stove]", "[close_drawer]"))
    runs = [run_scenario(load_scenario(path, [f"placer.type={p}"]), tmp_path / p, progress=False)
            for p in ("oracle", "random")]
    assert main(["report", *map(str, runs), "--out", str(tmp_path / "rep"), "--reference", "random"]) == 0
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert data["oracle"]["reference"] == "random" and "paired_vs_reference" not in data["random"]
    paired = data["oracle"]["paired_vs_reference"]["manip"]["all"]
    a = [r["manip_success"] for r in read_records(runs[0])]
    b = [r["manip_success"] for r in read_records(runs[1])]
    assert paired["pairs"] == 2 and paired["difference"] == pytest.approx((sum(a) - sum(b)) / 2)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Paired difference in manipulation SR to random" in md and "| oracle − random |" in md
    assert "Placement reachable" in md and "Retrieval SR" in md
    assert "| *navigator* | none | none |" in md  # every column names its navigator
    assert main(["report", *map(str, runs), "--out", str(tmp_path / "rep"), "--reference", "n2m"]) == 2
    assert "use one of ['oracle', 'random']" in capsys.readouterr().err


def test_try_runs_a_users_instruction_against_the_named_target(tmp_path, capsys):
    from ovmm.world.kitchen import build_kitchen
    from ovmm.world.tasks import get_task

    out = tmp_path / "try"
    text = "would you shut the drawer in the middle"
    assert main(["try", "close_drawer_disambig_three", "--layout", "5", "--target", "middle",
                 "--instruction", text, "--set", "navigator.type=none", "--set", "follower.type=teleport",
                 "--set", "placer.type=oracle", "--set", "policy.type=scripted_expert",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    (r,) = read_records(out)
    middle = get_task("close_drawer_disambig_three", build_kitchen(5, 0)).named()["middle"].name
    assert r["target"] == middle and r["instruction"] == text
    assert r["instance"]["pool"] == "user" and r["instance"]["instruction"] == text
    assert r["stages"]["manip"]["instruction"] == text  # the policy was told the user's words
    assert f"-> target {middle}" in printed and "first failed stage" in printed
    assert (out / "episodes" / "0000" / "episode.rrd").stat().st_size > 0
    assert replay_exact(out / "episodes" / "0000").identical
    # a target the task cannot have is refused before any work, listing the valid ones
    path = tmp_path / "bad.yaml"
    path.write_text("tasks: [close_drawer_disambig]\nlayouts: [5]\n"
                    "instructions: [{text: close the middle one, target: middle}]\n")
    with pytest.raises(ScenarioError, match=r"instructions\[0\].target: .*no target 'middle'; valid targets: "
                                            r"\['left', 'right'"):
        load_scenario(path)


@pytest.fixture
def halfway():
    """A test-only placer that stands halfway between the current pose and the oracle pose."""
    from moflo.placer import PLACERS, Placement, Placer, register_placer
    from moflo.settings import PLACER_SETTINGS
    from ovmm.world.geometry import BasePose

    @register_placer("halfway")
    class Halfway(Placer):
        PRIVILEGED = ("target_fixture",)

        def place(self, observation, instruction, current_pose, context):
            goal = context.oracle_pose()
            mid = (current_pose.as_array() + goal.as_array()) / 2
            return Placement(BasePose(mid[0], mid[1], goal.heading_rad), self.name)

    yield "halfway"
    PLACERS.pop("halfway")
    PLACER_SETTINGS.pop("halfway")


def test_a_second_look_places_again_from_the_first_placement(tmp_path, halfway):
    path = tmp_path / "fast.yaml"
    path.write_text(FAST.replace("[close_drawer, turn_on_stove]", "[close_drawer]")
                    .replace("episodes: 2", "episodes: 1").replace("type: oracle", f"type: {halfway}"))
    with pytest.raises(ScenarioError, match=r"placement.looks: 9 is out of range \[1, 5\]"):
        load_scenario(path, ["placement.looks=9"])
    one = read_records(run_scenario(load_scenario(path), tmp_path / "one", progress=False))[0]
    run = run_scenario(load_scenario(path, ["placement.looks=2"]), tmp_path / "two", progress=False)
    two = read_records(run)[0]
    assert "earlier_looks" not in one["stages"]
    (first,) = two["stages"]["earlier_looks"]
    assert first["place"]["predicted_pose"] == one["stages"]["place"]["predicted_pose"]
    # the second decision starts where the first drive ended, and ends nearer the oracle pose
    assert two["stages"]["place"]["current_pose"] == first["follow"]["reached_pose"]
    assert two["stages"]["place"]["position_error_m"] == pytest.approx(first["place"]["position_error_m"] / 2)
    assert two["placement_reachable"] and two["stages"]["follow"]["status"] == "reached"
    assert replay_exact(run / "episodes" / "0000").identical


def test_every_start_pose_is_one_the_planner_accepts():
    # Table 1 without the navigator, episode 35: its first draw was free but within the planner's
    # safety margin, so the planner refused to start and every placer failed it.
    import numpy as np

    from ovmm.episode import run_episode, sample_instance, sample_start_pose
    from ovmm.runner import episode_specs
    from ovmm.stages import Stages
    from ovmm.world.geometry import BasePose
    from ovmm.world.tasks import get_task

    scenario = load_scenario(ROOT / "scenarios" / "five_tasks.yaml",
                             ["navigator.type=none", "follower.type=teleport", "episodes=2",
                              "placer.type=oracle", "policy.type=scripted_expert"])
    stages = Stages(scenario)
    spec = next(s for s in episode_specs(scenario) if s.index == 35)
    env = stages.env(spec.layout, spec.style)
    try:
        task = get_task(spec.task, env.kitchen)
        rng = np.random.default_rng(spec.seed)
        inst = sample_instance(scenario, spec, task, rng)
        planner = stages.planner(env.kitchen, inst)
        bare = sample_start_pose(scenario, task, inst, rng, scenario.planner.clearance_m)  # the old rule
        assert not planner.is_valid(bare)
        record = run_episode(scenario, spec, stages, env).record
    finally:
        stages.close()
    assert planner.is_valid(BasePose(**record["start_pose"]))
    assert record["stages"]["plan"]["status"] != "failed" and record["placement_reachable"]
