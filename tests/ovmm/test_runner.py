"""The local worker pool: dead workers replaced, their episode retried once, output errors named."""

import errno
import json
import os
import signal
from pathlib import Path

import pytest

from ovmm.records import OutputError, finished_episodes, prepare_run_dir, read_episode
from ovmm.runner import _WorkerPool, episode_specs, run_scenario
from ovmm.scenario import scenario_from_dict

SCENARIO = {"name": "pool", "tasks": ["close_drawer"], "layouts": [0], "episodes": 4, "seed": 3,
            "navigator": {"type": "none"}, "placer": {"type": "oracle"}, "follower": {"type": "teleport"},
            "policy": {"type": "scripted_expert"}}


def _fake_worker(scenario_dict, run_dir, conn, die_on=None, die_times=0):
    """A worker that finishes every episode at once but dies (SIGKILL) on ``die_on`` ``die_times`` times."""
    conn.send(("ready", os.getpid()))
    while True:
        spec = conn.recv()
        if spec is None:
            return
        conn.send(("status", f"episode {spec.index}"))
        if spec.index == die_on:
            marker = Path(run_dir) / f"died_{len(list(Path(run_dir).glob('died_*')))}"
            if len(list(Path(run_dir).glob("died_*"))) < die_times:
                marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)
        conn.send(("done", spec.index))


def dies_once(scenario_dict, run_dir, conn):
    _fake_worker(scenario_dict, run_dir, conn, die_on=1, die_times=1)


def dies_always(scenario_dict, run_dir, conn):
    _fake_worker(scenario_dict, run_dir, conn, die_on=1, die_times=99)


def disk_full(scenario_dict, run_dir, conn):
    conn.send(("ready", os.getpid()))
    spec = conn.recv()
    conn.send(("output_error", spec.index, f"cannot write episodes to {run_dir}/episodes: No space left"))


def _pool(tmp_path, target, workers=2):
    scenario = scenario_from_dict(SCENARIO)
    prepare_run_dir(tmp_path, scenario.to_dict(), {})
    statuses = []
    pool = _WorkerPool(scenario, tmp_path, workers, on_status=lambda slot, text: statuses.append(text),
                       target=target)
    return pool, episode_specs(scenario), statuses


def test_a_worker_that_dies_is_replaced_and_its_episode_run_again(tmp_path):
    pool, specs, statuses = _pool(tmp_path, dies_once)
    done = sorted(pool.run(specs))
    assert done == [0, 1, 2, 3]
    assert pool.attempts[1] == 2 and all(pool.attempts[i] == 1 for i in (0, 2, 3))
    assert not (tmp_path / "episodes" / "0001").exists()  # it ran again (a fake run writes nothing)
    assert "episode 1" in statuses


def test_an_episode_whose_worker_dies_twice_is_recorded_as_failed(tmp_path):
    pool, specs, _ = _pool(tmp_path, dies_always)
    assert sorted(pool.run(specs)) == [0, 1, 2, 3]  # the run finishes
    record = read_episode(tmp_path / "episodes" / "0001")  # an intact record: counted, not re-run
    assert record["first_failed_stage"] == "worker" and not record["manip_success"]
    assert record["worker_died"] == {"reason": "killed by SIGKILL", "attempts": 2}
    assert finished_episodes(tmp_path) == {1}


def test_a_worker_that_cannot_write_stops_the_run_naming_the_folder(tmp_path):
    pool, specs, _ = _pool(tmp_path, disk_full, workers=1)
    with pytest.raises(OutputError, match="episodes: No space left"):
        list(pool.run(specs))


def test_disk_full_stops_a_run_and_keeps_the_finished_episodes(tmp_path, monkeypatch, capsys):
    import ovmm.runner as runner

    real = runner.write_episode
    calls = {"n": 0}

    def full_after_two(run_dir, index, record, files):
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(run_dir, index, record, files)

    monkeypatch.setattr(runner, "write_episode", full_after_two)
    scenario = scenario_from_dict(SCENARIO)
    out = tmp_path / "run"
    with pytest.raises(OutputError, match=rf"cannot write episodes to {out / 'episodes'}: No space left"):
        run_scenario(scenario, out, workers=1, progress=False)
    assert finished_episodes(out) == {0, 1}
    assert json.loads((out / "summary.json").read_text())["episodes"] == 2
    monkeypatch.setattr(runner, "write_episode", real)  # space again: the same command resumes
    run_scenario(scenario, out, workers=1, progress=False)
    assert finished_episodes(out) == {0, 1, 2, 3}


def test_a_run_directory_that_cannot_be_created_is_named(tmp_path, monkeypatch, capsys):
    from ovmm.cli import main

    scenario = tmp_path / "s.yaml"
    scenario.write_text(json.dumps(SCENARIO))
    blocker = tmp_path / "file"
    blocker.write_text("")  # a file where the run's parent folder should be: the folder cannot be made
    code = main(["run", str(scenario), "--out", str(blocker / "run"), "--workers", "1", "--quiet"])
    assert code == 3
    assert f"cannot write episodes to {blocker / 'run' / 'episodes'}" in capsys.readouterr().err


def test_an_episode_whose_worker_died_says_so_on_replay(tmp_path):
    from ovmm.replay import replay_exact

    pool, specs, _ = _pool(tmp_path, dies_always)
    list(pool.run(specs))
    with pytest.raises(ValueError, match="killed by SIGKILL every time it ran it; nothing to replay"):
        replay_exact(tmp_path / "episodes" / "0001")


def test_workers_building_the_same_memory_take_turns(tmp_path, caplog):
    import threading
    import time

    from ovmm.stages import _exclusive

    order = []
    lock = tmp_path / "m.lock"

    def second():
        with _exclusive(lock, "waiting for the view memory"):
            order.append("second")

    with caplog.at_level("INFO", logger="ovmm.stages"), _exclusive(lock, "unused"):
        t = threading.Thread(target=second)
        t.start()
        time.sleep(0.3)
        order.append("first done")
    t.join(5)
    assert order == ["first done", "second"]
    assert "waiting for the view memory" in caplog.text


def test_dispatch_starts_every_cell_before_the_second_episode_of_any():
    from ovmm.runner import dispatch_order

    specs = episode_specs(scenario_from_dict({**SCENARIO, "layouts": [0, 1, 2], "episodes": 2}))
    order = [s.index for s in dispatch_order(specs)]
    assert order == [0, 2, 4, 1, 3, 5] and sorted(order) == [s.index for s in specs]


def test_a_run_stored_with_flat_stage_sections_resumes_and_another_scenario_is_refused(tmp_path):
    import json

    from ovmm.records import RunDirError

    scenario = scenario_from_dict(SCENARIO)
    stored = scenario.to_dict()
    stored["follower"] = {**stored["follower"], "type": "pose_tracking"}
    stored["navigator"] = {"type": "none", "memory_spacing_m": 0.5, "memory_headings": 8,
                           "clip_weights": None, "weights": None}  # the flat section of older runs
    (tmp_path / "scenario.json").write_text(json.dumps(stored))
    resolved = scenario_from_dict(stored).to_dict()
    prepare_run_dir(tmp_path, resolved, {})  # the same scenario: it resumes
    assert json.loads((tmp_path / "scenario.json").read_text()) == stored  # and is left as written
    with pytest.raises(RunDirError, match="different scenario"):
        prepare_run_dir(tmp_path, {**resolved, "episodes": resolved["episodes"] + 1}, {})


def test_a_run_resumes_only_with_the_weights_its_episodes_ran_with(tmp_path, monkeypatch):
    import ovmm.records as records
    from ovmm.records import RunDirError

    scenario = scenario_from_dict(SCENARIO).to_dict()
    v2 = {"policy": "/clone/a/artifacts/policy/bc_transformer.pt sha256:aa"}
    prepare_run_dir(tmp_path, scenario, v2)
    prepare_run_dir(tmp_path, scenario, {"policy": "x.pt sha256:bb"})  # nothing finished yet: no mix
    prepare_run_dir(tmp_path, scenario, v2)
    monkeypatch.setattr(records, "finished_episodes", lambda run_dir: {0})
    prepare_run_dir(tmp_path, scenario, {"policy": "/clone/b/artifacts/policy/bc_transformer.pt sha256:aa"})
    with pytest.raises(RunDirError, match=r"other weights .*policy: stored .*sha256:aa, now x.pt sha256:bb"):
        prepare_run_dir(tmp_path, scenario, {"policy": "x.pt sha256:bb"})
    assert "sha256:aa" in (tmp_path / "versions.json").read_text()  # what the run ran with is kept
    (tmp_path / "versions.json").write_text(json.dumps({"packages": {}, "artifacts": {}}))  # an older run
    with pytest.raises(RunDirError, match="not recorded when the run started"):
        prepare_run_dir(tmp_path, scenario, v2)


def test_the_shipped_policy_is_recorded_with_its_hash():
    from manip.settings import SHIPPED_POLICY
    from ovmm.files import file_sha256
    from ovmm.runner import _artifacts

    bc = scenario_from_dict({**SCENARIO, "policy": {"type": "bc_transformer"}})
    assert _artifacts(bc) == {"policy": f"{SHIPPED_POLICY} sha256:{file_sha256(SHIPPED_POLICY)}"}
    assert _artifacts(scenario_from_dict(SCENARIO)) == {}  # the scripted expert loads no weights


def test_a_worker_keeps_a_bounded_number_of_kitchens_and_closes_the_ones_it_drops(monkeypatch):
    import ovmm.stages as stages_module

    class FakeEnv:
        def __init__(self, layout, style):
            self.key, self.closed = (layout, style), False

        def close(self):
            self.closed = True

    monkeypatch.setattr(stages_module, "make_env", FakeEnv)
    stages = stages_module.Stages(scenario_from_dict(SCENARIO))
    kitchens = [(layout, 0) for layout in range(stages_module.MAX_ENVS + 2)]
    envs = [stages.env(*k) for k in kitchens]
    assert stages.env(*kitchens[-1]) is envs[-1]  # a kept kitchen is the same object
    assert [e.closed for e in envs] == [True, True] + [False] * stages_module.MAX_ENVS
    stages.env(*kitchens[2])  # used again: now the newest, so the next new kitchen drops kitchens[3]
    stages.env(9, 0)
    assert envs[3].closed and not envs[2].closed
    assert len(stages._envs) == stages_module.MAX_ENVS
    assert stages.env(*kitchens[0]) is not envs[0]  # a dropped kitchen is built again
