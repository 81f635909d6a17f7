"""Rollout outcomes as the placers' training signal: pools, oracle majorities and padded arrays."""

import json

import numpy as np
import pytest

from moflo.outcomes import RolloutPools, pool_arrays, tuple_keys
from ovmm.rollout_file import oracle_outcomes, read_rollouts, rollout_key


def _row(task, layout, target, k, x, success, box=None):
    row = {"task": task, "layout": layout, "target": target, "offset_index": k,
           "pose": {"x_m": x, "y_m": 0.0, "heading_rad": 0.0}, "success": success}
    if box is not None:
        row["box"] = box
    return row


@pytest.fixture
def rollouts_file(tmp_path):
    rows = [_row("close_drawer", 0, "d1", 0, 1.0, True, "oracle"),
            _row("close_drawer", 0, "d1", 1, 1.1, False, "near"),
            _row("close_drawer", 0, "d1", 2, 1.2, True, "wide"),
            _row("close_drawer", 1, "d2", 0, 2.0, False),  # no box field (older files): offset 0 = oracle
            _row("close_drawer", 1, "d2", 0, 2.0, False), _row("close_drawer", 1, "d2", 0, 2.0, True)]
    path = tmp_path / "r.jsonl"
    # A killed run leaves a truncated last line.
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"task": "trunc')
    return path


def test_reading_drops_a_truncated_last_line_and_keys_rows(rollouts_file):
    rows = read_rollouts(rollouts_file)
    assert len(rows) == 6 and rollout_key(rows[1]) == ("close_drawer", 0, "d1", 1)
    assert read_rollouts(rollouts_file.parent / "none.jsonl") == []
    # The oracle outcome is the majority of a target's oracle rollouts (2 of 3 fail at d2).
    assert oracle_outcomes(rows) == {("close_drawer", 0, "d1"): True, ("close_drawer", 1, "d2"): False}


def test_pools_hold_every_start_pose_and_pad_per_tuple(rollouts_file):
    pools = RolloutPools.load([rollouts_file])
    key = ("close_drawer", 0, "d1")
    np.testing.assert_array_equal(pools.poses[key][:, 0], [1.0, 1.1, 1.2])
    np.testing.assert_array_equal(pools.success[key], [True, False, True])
    assert pools.summary()["per_task"]["close_drawer"] == {"rollouts": 6, "successes": 3, "targets": 2,
                                                           "oracle_failures": 1}
    keys = [key, ("close_drawer", 1, "d2"), ("close_drawer", 2, "nowhere")]
    poses, success, valid = pool_arrays(pools, keys, successes_only=True)
    assert poses.shape == (3, 2, 3)  # the widest pool of successes: d1's two
    np.testing.assert_array_equal(valid, [[True, True], [True, False], [False, False]])
    np.testing.assert_array_equal(poses[0, :, 0], [1.0, 1.2])
    assert success[valid].all()
    _, _, valid_all = pool_arrays(pools, keys, successes_only=False)
    assert valid_all.sum(1).tolist() == [3, 3, 0]


def test_a_missing_file_names_the_command_that_writes_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="ovmm data rollouts --out"):
        RolloutPools.load([tmp_path / "absent.jsonl"])


def test_tuple_keys_come_from_the_corpus_arrays():
    arrays = {"tuple_obs": np.array([1, 0]), "obs_task": np.array(["a", "b"]),
              "obs_layout": np.array([3, 4]), "tuple_target": np.array(["t1", "t2"])}
    assert tuple_keys(arrays, np.array([0, 1])) == [("b", 4, "t1"), ("a", 3, "t2")]
