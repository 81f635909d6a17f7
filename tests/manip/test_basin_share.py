"""Placements judged against a basin in the oracle pose's own frame."""

import json
import math

import pytest

from manip.basin_share import basin_shares, in_basin, load_basins, oracle_frame_offset

OFFSETS = [-0.1, 0.0, 0.1]
# success_rate[i][j]: dx = OFFSETS[i], dy = OFFSETS[j]; only the oracle cell and one step forward succeed
RATE = [[0, 0, 0], [0, 1, 0], [0, 1, 0]]
BASIN = {"task": "close_drawer", "layout": 2, "offsets_m": OFFSETS, "spacing_m": 0.1,
         "headings": {"0.0": {"success_rate": RATE}}}


def _record(dx, dy, dh_deg, success, task="close_drawer", layout=2, reached=True):
    oracle = {"x_m": 1.0, "y_m": 2.0, "heading_rad": math.pi / 2}  # facing +y: forward is +y, left is -x
    pose = {"x_m": 1.0 - dy, "y_m": 2.0 + dx, "heading_rad": math.pi / 2 + math.radians(dh_deg)}
    follow = {"reached_pose": pose} if reached else {"status": "blocked"}
    return {"task": task, "layout": layout, "manip_success": success,
            "stages": {"place": {"oracle_pose": oracle}, "follow": follow,
                       "manip": {"ok": 1} if reached else {}}}


def test_offsets_are_taken_in_the_oracle_frame():
    r = _record(0.1, -0.05, 10, True)
    stages = r["stages"]
    dx, dy, dh = oracle_frame_offset(stages["follow"]["reached_pose"], stages["place"]["oracle_pose"])
    assert (dx, dy, math.degrees(dh)) == pytest.approx((0.1, -0.05, 10))


def test_a_pose_is_inside_only_on_a_successful_cell_near_a_measured_heading():
    assert in_basin(BASIN, 0.09, 0.02, 0.0)
    assert not in_basin(BASIN, -0.1, 0.0, 0.0)  # a failed cell
    assert not in_basin(BASIN, 0.0, 0.0, math.radians(10))  # turned beyond the tolerance
    assert in_basin(BASIN, 0.0, 0.0, math.radians(10), heading_tol_deg=12)
    assert not in_basin(BASIN, 0.4, 0.0, 0.0)  # beyond the grid


def test_shares_count_unreached_placements_outside_and_split_success(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "basin.json").write_text(json.dumps(BASIN))
    basins = load_basins(tmp_path)
    records = [_record(0, 0, 0, True), _record(0.1, 0, 2, False), _record(-0.1, 0.1, 0, True),
               _record(0, 0, 0, False, reached=False), _record(0, 0, 0, True, layout=3)]
    rows = basin_shares(records, basins)
    row = rows["close_drawer"]
    assert (row["episodes"], row["no_basin"], row["handed_over"], row["in_basin"]) == (5, 1, 3, 2)
    assert row["share_in_basin"] == pytest.approx(2 / 4)
    assert (row["manip_sr_in"], row["manip_sr_out"]) == (0.5, 1.0)
    assert rows["all"]["in_basin"] == 2
    with pytest.raises(FileNotFoundError, match="no basin.json"):
        load_basins(tmp_path / "a" / "nothing")
