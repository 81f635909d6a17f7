"""Damaged run directories: each bad file is named, never counted, and nothing already written is lost."""

import json
import logging
import os

import pytest

from ovmm.cli import main
from ovmm.records import RunDirError, damaged_episodes, read_records, without_timings
from ovmm.replay import replay_exact
from ovmm.runner import run_scenario
from ovmm.scenario import load_scenario

SCENARIO = """
name: fast
tasks: [close_drawer]
layouts: [0]
episodes: 3
seed: 11
navigator: {type: none}
start: {type: view_pose, jitter_m: 0.1, jitter_rad: 0.1}
placer: {type: oracle}
follower: {type: teleport}
policy: {type: scripted_expert}
"""
@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("damaged")
    os.environ.setdefault("OVMM_CACHE", str(root / "cache"))
    path = root / "fast.yaml"
    path.write_text(SCENARIO)
    return path, run_scenario(load_scenario(path), root / "clean", progress=False)


def _copy(run, tmp_path):
    import shutil

    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return dst


def _cut(path, n):
    path.write_bytes(path.read_bytes()[:n])


@pytest.mark.parametrize("damage, problem", [
    (lambda d: _cut(d / "record.json", 200), "record.json is not valid JSON"),
    (lambda d: (d / "replay.npz").unlink(), "replay.npz is missing"),
    (lambda d: _cut(d / "replay.npz", 500), "replay.npz is cut short"),
    (lambda d: (d / "record.json").write_text(json.dumps({"episode": 1})), "record.json lacks"),
])
def test_a_damaged_episode_is_named_skipped_and_run_again(clean_run, tmp_path, caplog, damage, problem):
    path, clean = clean_run
    run = _copy(clean, tmp_path)
    ep = run / "episodes" / "0001"
    damage(ep)
    assert list(damaged_episodes(run)) == [1] and damaged_episodes(run)[1].startswith(problem)
    # report: skipped with a warning, not counted
    with caplog.at_level(logging.WARNING):
        assert [r["episode"] for r in read_records(run)] == [0, 2]
    assert any("0001" in m and problem in m for m in caplog.messages)
    assert main(["report", str(run), "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "1 damaged episode(s) skipped, not counted" in md and problem in md
    # replay: refused, naming the file
    assert main(["replay", str(ep)]) == 2
    # resume: the damaged directory is kept aside and the episode runs again, the same as the clean one
    run_scenario(load_scenario(path), run, progress=False)
    kept = list((run / "damaged").iterdir())
    assert len(kept) == 1 and kept[0].name.startswith("0001-")  # the damaged files are kept
    assert list(map(without_timings, read_records(run))) == list(map(without_timings, read_records(clean)))
    assert replay_exact(run / "episodes" / "0001").identical


def test_a_damaged_scenario_json_is_refused_by_run_report_and_replay(clean_run, tmp_path, capsys):
    path, clean = clean_run
    run = _copy(clean, tmp_path)
    (run / "scenario.json").write_text('{"name": "fast", "tasks": ["close_dr')
    with pytest.raises(RunDirError, match=r"scenario.json is damaged \(not valid JSON"):
        run_scenario(load_scenario(path), run, progress=False)
    assert main(["report", str(run), "--out", str(tmp_path / "rep")]) == 2
    assert "scenario.json is damaged" in capsys.readouterr().err
    assert not (tmp_path / "rep").exists()  # a refused report writes nothing, not even its folder
    assert main(["replay", str(run / "episodes" / "0000")]) == 2
    assert "scenario.json is damaged" in capsys.readouterr().err
    assert len(list((run / "episodes").iterdir())) == 3  # nothing was removed


def test_a_summary_cut_short_is_rebuilt_from_the_records(clean_run, tmp_path):
    path, clean = clean_run
    run = _copy(clean, tmp_path)
    (run / "summary.json").write_text('{"episodes": 3, "tas')
    assert main(["report", str(run), "--out", str(tmp_path / "rep")]) == 0  # reads the records, not it
    run_scenario(load_scenario(path), run, progress=False)  # nothing to run; the summary is rewritten
    assert json.loads((run / "summary.json").read_text())["episodes"] == 3
