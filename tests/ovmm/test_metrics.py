import math

import pytest

from ovmm.metrics import outcome, paired_difference, paired_summary, rate, summarise, wilson_interval


@pytest.mark.parametrize("successes, trials, lo, hi", [
    # Newcombe (1998), Two-sided confidence intervals for the single proportion, Table I, method 3
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718),
])
def test_wilson_interval_matches_published_values(successes, trials, lo, hi):
    got = wilson_interval(successes, trials)
    assert got == pytest.approx((lo, hi), abs=5e-5)


def test_rate_of_no_trials_is_unknown():
    assert rate(0, 0) == {"successes": 0, "trials": 0, "rate": None, "ci95": [0.0, 1.0]}


def _record(i, task, nav, manip, plan="exact", follow="reached", new=True, retrieval=None):
    r = {"episode": i, "seed": 100 + i, "task": task, "layout": 0, "style": 0, "nav_success": nav,
         "manip_success": manip, "first_failed_stage": None if manip else "manip",
         "stages": {"plan": {"status": plan}, "follow": {"status": follow}}}
    if new:
        r.update(placement_reachable=plan == "exact", retrieval_success=retrieval)
    return r


def test_records_written_before_reachability_are_judged_by_the_new_rule():
    # an old record: the plan failed, the robot stayed where the target is visible, counted a success
    old = _record(0, "close_drawer", True, False, plan="approximate", follow="skipped", new=False)
    assert outcome(old, "reachable") is False
    assert outcome(old, "nav") is False
    reached = _record(1, "close_drawer", True, True, new=False)
    assert outcome(reached, "nav") is True and outcome(reached, "reachable") is True


def test_summary_reports_each_outcome_per_task_and_the_mean_over_tasks():
    recs = [_record(0, "a", True, True, retrieval=True), _record(1, "a", False, False, plan="approximate",
                                                                  follow="skipped", retrieval=False),
            _record(2, "b", True, False), _record(3, "b", True, True)]
    s = summarise(recs)
    assert s["tasks"]["a"]["reachable"]["successes"] == 1 and s["tasks"]["a"]["nav"]["successes"] == 1
    assert s["tasks"]["a"]["retrieval"] == rate(1, 2)
    assert s["tasks"]["b"]["retrieval"]["trials"] == 0  # no navigator ran: not counted
    assert s["tasks"]["b"]["manip"]["rate"] == 0.5
    assert s["mean"]["manip"]["mean_over_tasks"] == pytest.approx(0.5)
    assert s["mean"]["nav"]["mean_over_tasks"] == pytest.approx((0.5 + 1.0) / 2)
    assert s["mean"]["nav"]["pooled"]["successes"] == 3
    assert s["tasks"]["a"]["first_failed_stage"] == {"manip": 1, "none": 1}


def test_summary_counts_the_unmet_conditions_of_failed_manipulations():
    def with_manip(i, success, conditions):
        r = _record(i, "close_drawer_disambig", True, success)
        r["stages"]["manip"] = {"success": success}
        if conditions is not None:
            r["stages"]["manip"]["conditions"] = conditions
        return r

    recs = [with_manip(0, False, {"named_closed": True, "others_open": False}),  # closed both
            with_manip(1, False, {"named_closed": False, "others_open": True}),
            with_manip(2, False, {"named_closed": False, "others_open": False}),
            with_manip(3, True, {"named_closed": True, "others_open": True}),
            with_manip(4, False, None),  # written before the conditions were kept
            _record(5, "close_drawer_disambig", False, False)]  # the policy never ran
    unmet = summarise(recs)["tasks"]["close_drawer_disambig"]["unmet_conditions"]
    assert unmet == {"named_closed": 2, "others_open": 2, "unrecorded": 1}


def test_paired_difference_against_hand_computed_mcnemar():
    # 8 episodes only a succeeds, 2 only b, 10 both, 0 neither
    a = [True] * 8 + [False] * 2 + [True] * 10
    b = [False] * 8 + [True] * 2 + [True] * 10
    d = paired_difference(a, b)
    assert d["pairs"] == 20 and d["a_only"] == 8 and d["b_only"] == 2
    assert d["difference"] == pytest.approx(0.3)
    assert d["p_mcnemar"] == pytest.approx(2 * (1 + 10 + 45) / 2**10)  # two-sided binomial, k <= 2 of 10
    # near the normal approximation 0.3 +- 1.96 sqrt((8 + 2) - (8 - 2)^2 / 20) / 20 = [0.02, 0.58]
    half = 1.96 * math.sqrt(10 - 36 / 20) / 20
    assert d["ci95"] == pytest.approx([0.3 - half, 0.3 + half], abs=0.05)
    # the same outcomes: no difference, p = 1, a zero-width interval
    same = paired_difference(a, a)
    assert same["difference"] == 0.0 and same["ci95"] == [0.0, 0.0] and same["p_mcnemar"] == 1.0
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference(a, b[:-1])


def test_paired_summary_pairs_episodes_by_identity_not_by_order():
    a = [_record(i, "t", True, i % 2 == 0) for i in range(6)]
    b = [_record(i, "t", True, False) for i in reversed(range(6))] + [_record(9, "t", True, True)]
    s = paired_summary(a, b)
    assert s["all"]["pairs"] == 6 and s["all"]["a_only"] == 3 and s["all"]["b_only"] == 0
    assert s["tasks"]["t"]["difference"] == pytest.approx(0.5)
    assert math.isclose(s["all"]["p_mcnemar"], 0.25)


def test_report_labels_name_the_navigator_only_where_it_tells_runs_apart():
    from pathlib import Path

    from ovmm.report import _label

    taken: dict[str, str] = {}
    sem = {"placer": {"type": "moflo"}, "navigator": {"type": "semantic"}}
    learned = {"placer": {"type": "moflo"}, "navigator": {"type": "learned"}}
    assert _label(Path("runs/a"), sem, taken) == "moflo"
    assert _label(Path("runs/b"), learned, taken) == "moflo [learned]"
    assert _label(Path("runs/c"), sem, taken) == "moflo (c)"  # same placer and navigator: its folder
    n2m = {"placer": {"type": "n2m"}, "navigator": {"type": "semantic"}}
    assert _label(Path("runs/d"), n2m, taken) == "n2m"
    # a run that placed twice says so; a stored run without a placement section placed once
    twice = {**learned, "placement": {"looks": 2}}
    assert _label(Path("runs/e"), twice, taken) == "moflo [learned, 2 looks]"
    assert _label(Path("runs/f"), {"placer": {"type": "n2m"}, "navigator": {"type": "learned"},
                                   "placement": {"looks": 1}}, taken) == "n2m [learned]"
