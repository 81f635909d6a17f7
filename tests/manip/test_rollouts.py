import json

import pytest

from manip.policies import make_policy
from manip.rollouts import oracle_outcomes, read_rollouts, run_rollouts


def test_rollouts_from_the_oracle_and_around_it_resume(tmp_path):
    out = tmp_path / "r" / "rollouts.jsonl"
    expert = make_policy("scripted_expert")
    rows = run_rollouts(["close_drawer"], [0], 2, out, policy=expert)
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


def test_rollouts_reject_unknown_tasks(tmp_path):
    with pytest.raises(ValueError, match="valid tasks"):
        run_rollouts(["fly"], [0], 1, tmp_path / "r.jsonl", policy=object())
