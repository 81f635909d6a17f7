"""The placer evaluation's summary: per-task means, medians and shares against hand-computed values."""

import pytest

from moflo.evaluate import _heading_error_deg, _summarise, shipped_checkpoint
from moflo.settings import PLACER_SETTINGS


def test_summary_statistics_match_hand_computed_values():
    pairs = ((1.0, 2.0), (3.0, 8.0), (8.0, 1.0))
    rows = [{"task": "a", "position_cm": p, "heading_deg": h} for p, h in pairs]
    rows.append({"task": "b", "position_cm": 4.0, "heading_deg": 4.0, "in_basin": True})
    per_task = _summarise(rows)
    a = per_task["a"]
    assert a["n"] == 3 and a["position_cm_mean"] == pytest.approx(4.0) and a["position_cm_median"] == 3.0
    assert a["heading_deg_mean"] == pytest.approx(11 / 3) and a["heading_deg_median"] == 2.0
    assert a["within_5cm_5deg"] == pytest.approx(1 / 3)  # only (1 cm, 2 deg)
    assert a["share_in_policy_basin"] is None and per_task["b"]["share_in_policy_basin"] == 1.0
    overall = _summarise(rows, by_task=False)
    assert overall["n"] == 4 and overall["position_cm_mean"] == pytest.approx(4.0)


def test_heading_error_is_the_short_way_round():
    assert _heading_error_deg(3.0, -3.0) == pytest.approx(360 - 6 * 180 / 3.141592653589793)
    assert _heading_error_deg(0.1, 0.0) == pytest.approx(5.729577951308232)


def test_an_unset_checkpoint_is_the_shipped_one_the_harness_uses():
    shipped = PLACER_SETTINGS["regression"]().default_checkpoint("close_drawer")
    assert shipped_checkpoint("regression") == shipped
    assert shipped_checkpoint("regression").endswith("artifacts/moflo/regression.pt")
    n2m = shipped_checkpoint("n2m")
    assert n2m["turn_on_stove"].endswith("n2m_turn_on_stove.pt")
    assert n2m["close_drawer_disambig_three"].endswith("n2m_close_drawer_disambig.pt")  # its fallback
    assert shipped_checkpoint("random") is None and shipped_checkpoint("oracle") is None
