import json

import pytest

from manip.policies import make_policy
from manip.rollouts import run_rollouts
from ovmm.rollout_file import oracle_outcomes, read_rollouts


def test_rollouts_from_the_oracle_and_around_it_resume(tmp_path):
    out = tmp_path / "r" / "rollouts.jsonl"
    expert = make_policy("scripted_expert")
    rows = run_rollouts(["close_drawer"], [0], 2, out, policy=expert, progress=True)  # the CLI logs
    n = len(rows)
    assert n >= 2 and n % 2 == 0  # two per target fixture
    first = [r for r in rows if r["offset_index"] == 0]
    assert all(r["pose"] == r["oracle"] for r in first)
    assert all(r["pose"] != r["oracle"] for r in rows if r["offset_index"] == 1)
    outcomes = oracle_outcomes(rows)
    assert set(outcomes) == {("close_drawer", 0, r["target"]) for r in first}
    assert all(outcomes.values())  # the expert succeeds from the oracle
    # A torn last line (a killed run) is dropped and re-run; finished rows are never repeated.
    text = out.read_text().splitlines()
    out.write_text("\n".join(text[:-1]) + "\n" + text[-1][:10])
    again = run_rollouts(["close_drawer"], [0], 2, out, policy=expert)
    assert len(again) == n and len(read_rollouts(out)) == n
    written = [json.loads(x)["offset_index"] for x in out.read_text().splitlines()]
    assert written == [r["offset_index"] for r in again]
    with pytest.raises(ValueError, match="other settings"):  # another seed would silently skip rows
        run_rollouts(["close_drawer"], [0], 2, out, policy=expert, seed=5)


def test_rollouts_reject_unknown_tasks(tmp_path):
    with pytest.raises(ValueError, match="valid tasks"):
        run_rollouts(["fly"], [0], 1, tmp_path / "r.jsonl", policy=object())


def test_odd_offsets_come_from_the_near_box_and_sampler_rows_from_the_sampler(tmp_path):
    import math

    from manip.rollouts import RolloutBox
    from ovmm.world.geometry import BasePose

    expert = make_policy("scripted_expert")
    box = RolloutBox()
    rows = run_rollouts(["close_drawer"], [0], 3, tmp_path / "box.jsonl", policy=expert, box=box)
    for r in rows:
        assert r["box"] == ("oracle", "near", "wide")[r["offset_index"]]
        pose, oracle = BasePose.from_dict(r["pose"]), BasePose.from_dict(r["oracle"])
        fwd, lat, head = box.halves(r["offset_index"]) if r["offset_index"] else (0, 0, 0)
        dx, dy = pose.x_m - oracle.x_m, pose.y_m - oracle.y_m
        c, s = math.cos(oracle.heading_rad), math.sin(oracle.heading_rad)
        assert abs(c * dx + s * dy) <= fwd + 1e-9 and abs(-s * dx + c * dy) <= lat + 1e-9
        dh = (pose.heading_rad - oracle.heading_rad + math.pi) % (2 * math.pi) - math.pi
        assert abs(dh) <= head + 1e-9
    sampled = run_rollouts(["close_drawer"], [0], 1, tmp_path / "s.jsonl", policy=expert, source="sampler")
    assert sampled and all(r["box"] == "sampler" and r["pose"] != r["oracle"] for r in sampled)
    assert oracle_outcomes(sampled) == {}  # no sampler row stands for the oracle
    with pytest.raises(ValueError, match="valid sources"):
        run_rollouts(["close_drawer"], [0], 1, tmp_path / "x.jsonl", policy=expert, source="grid")


def test_oracle_outcomes_take_the_majority_over_files():
    def row(success, offset=0):
        return {"task": "t", "layout": 0, "target": "f", "offset_index": offset, "success": success}

    assert oracle_outcomes([row(True), row(False), row(False)]) == {("t", 0, "f"): False}
    assert oracle_outcomes([row(True), row(False)]) == {("t", 0, "f"): True}
    assert oracle_outcomes([row(False, 1)]) == {}
