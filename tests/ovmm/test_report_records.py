"""Report and record helpers against hand-computed values: placement errors, files, determinism."""

import math

import pytest

from ovmm.records import (
    episode_dir_name,
    finished_episodes,
    read_episode,
    read_records,
    without_timings,
    write_episode,
)
from ovmm.report import _episode_poses, _placements, kitchen_file_stem


def _record(pred, oracle, task="close_drawer", manip=True, nav=True):
    return {"task": task, "layout": 2, "style": 1, "manip_success": manip, "nav_success": nav,
            "placement_reachable": True, "start_pose": {"x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0},
            "instance": {"initial_joints": {"drawer_1": 0.3}},
            "stages": {"nav": {"query_pose": {"x_m": 1.0, "y_m": 1.0, "heading_rad": 0.5}},
                       "place": {"predicted_pose": pred, "oracle_pose": oracle}}}


def test_placement_errors_are_in_the_oracle_frame():
    oracle = {"x_m": 2.0, "y_m": 1.0, "heading_rad": math.pi / 2}  # facing +y
    pred = {"x_m": 1.9, "y_m": 1.3, "heading_rad": -math.pi + 0.1}  # 0.3 m ahead, 0.1 m to its right
    (row,) = _placements([_record(pred, oracle, manip=False)])
    assert row["forward_m"] == pytest.approx(0.3) and row["left_m"] == pytest.approx(0.1)
    # -pi + 0.1 - pi/2 wraps to pi/2 + 0.1, the short way round.
    assert row["heading_rad"] == pytest.approx(math.pi / 2 + 0.1)
    assert row["manip_success"] is False and row["nav_success"] is True
    assert _placements([_record(None, oracle)]) == []  # nothing placed (navigation failed)


def test_episode_poses_carry_the_scene_and_every_pose():
    oracle = {"x_m": 2.0, "y_m": 1.0, "heading_rad": 0.0}
    (ep,) = _episode_poses([_record(oracle, oracle)])
    assert (ep["layout"], ep["style"], ep["initial_joints"]) == (2, 1, {"drawer_1": 0.3})
    assert ep["query"]["heading_rad"] == 0.5 and ep["predicted"] == ep["oracle"] == oracle
    assert kitchen_file_stem("moflo [learned] (run 2)") == "kitchen_moflo_learned_run_2"


def test_an_episode_written_is_read_back_and_timings_are_not_part_of_determinism(tmp_path):
    import io

    import numpy as np

    (tmp_path / "episodes").mkdir()
    record = {"episode": 7, "seed": 7, "task": "close_drawer", "layout": 0, "style": 0, "nav_success": True,
              "manip_success": True, "first_failed_stage": None, "wall_s": 3.2,
              "stages": {"plan": {"planning_time_s": 0.1, "status": "exact"}}}
    replay = io.BytesIO()
    np.savez(replay, steps=np.arange(3))
    path = write_episode(tmp_path, 7, record, {"replay.npz": replay.getvalue()})
    assert path.name == episode_dir_name(7) == "0007"
    assert read_episode(path) == record and finished_episodes(tmp_path) == {7}
    assert read_records(tmp_path) == [record]
    timeless = without_timings(record)
    assert "wall_s" not in timeless and timeless["stages"] == {"plan": {"status": "exact"}}
    assert not list((tmp_path / "episodes").glob(".*"))  # no temporary directory left behind
    (path / "replay.npz").write_bytes(replay.getvalue()[:20])  # cut short: the episode is damaged
    with pytest.raises(ValueError, match="replay.npz is cut short"):
        read_episode(path)
    assert finished_episodes(tmp_path) == set()
