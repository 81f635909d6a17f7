"""Success-rate statistics: Wilson score intervals and per-task aggregation of episode records."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

#: z for a two-sided 95 % interval.
Z_95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when there are no trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(successes: int, trials: int) -> dict:
    """Rate with its Wilson 95 % interval, JSON-ready."""
    lo, hi = wilson_interval(successes, trials)
    return {"successes": successes, "trials": trials,
            "rate": successes / trials if trials else None, "ci95": [lo, hi]}


#: The outcomes reported per task, in pipeline order. ``retrieval`` counts only episodes that had
#: a navigator (its record value is None otherwise); the others count every episode.
OUTCOMES = ("retrieval", "reachable", "nav", "manip")
_RECORD_KEY = {"retrieval": "retrieval_success", "reachable": "placement_reachable",
               "nav": "nav_success", "manip": "manip_success"}


def outcome(record: dict, key: str):
    """One of :data:`OUTCOMES` of an episode record, judged by the current rules.

    Records written before reachability was recorded are judged from their stages: reachable
    when the plan to the placer's pose was exact, a navigation success only if that pose was
    also reached (their stored ``nav_success`` judged visibility alone).
    """
    if key in ("reachable", "nav") and "placement_reachable" not in record:
        stages = record.get("stages", {})
        reachable = stages.get("plan", {}).get("status") == "exact"
        if key == "reachable":
            return reachable
        return bool(record["nav_success"]) and stages.get("follow", {}).get("status") == "reached"
    return record.get(_RECORD_KEY[key])


def _outcome_rate(records: list[dict], key: str) -> dict:
    values = [outcome(r, key) for r in records]
    if key == "retrieval":
        values = [v for v in values if v is not None]
    return rate(sum(bool(v) for v in values), len(values))


def summarise(records: list[dict]) -> dict:
    """Retrieval, reachability, navigation and manipulation success per task and overall.

    Navigation success is judged at the placer's pose (reached, target visible); see
    :mod:`ovmm.episode`. The overall figures are means over tasks (each task weighted equally, as
    in the paper's tables), with the pooled Wilson interval of all episodes alongside. Also
    counted per task: the first failing stage, and for the episodes whose policy ran and failed,
    how often each of the task's sub-conditions was unmet (``stages.manip.conditions``; records
    written before they were kept count under ``unrecorded``).
    """
    by_task: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        by_task[r["task"]].append(r)
    tasks = {}
    for task, rs in sorted(by_task.items()):
        failed: dict[str, int] = defaultdict(int)
        unmet: dict[str, int] = defaultdict(int)
        for r in rs:
            failed[r.get("first_failed_stage") or "none"] += 1
            manip = r.get("stages", {}).get("manip") or {}
            if manip and not manip.get("success"):
                conditions = manip.get("conditions")
                for name in ([k for k, ok in conditions.items() if not ok] if conditions is not None
                             else ["unrecorded"]):
                    unmet[name] += 1
        tasks[task] = {"episodes": len(rs), **{k: _outcome_rate(rs, k) for k in OUTCOMES},
                       "first_failed_stage": dict(sorted(failed.items())),
                       "unmet_conditions": dict(sorted(unmet.items()))}
    mean = {}
    for key in OUTCOMES:
        rates = [t[key]["rate"] for t in tasks.values() if t[key]["rate"] is not None]
        mean[key] = {"mean_over_tasks": sum(rates) / len(rates) if rates else None,
                     "pooled": _outcome_rate(records, key)}
    return {"episodes": len(records), "tasks": tasks, "mean": mean}


def episode_key(record: dict) -> tuple:
    """What identifies one episode across runs of the same scenario: index, seed and cell."""
    return (record["episode"], record["seed"], record["task"], record["layout"], record["style"])


def paired_difference(a: list[bool], b: list[bool], confidence: float = 0.95, n_resamples: int = 10_000,
                      seed: int = 0) -> dict:
    """Success-rate difference ``a - b`` over the same episodes, with a paired test and interval.

    The interval is a paired percentile bootstrap over episodes (``scipy.stats.bootstrap``, the
    per-episode differences resampled together); the p-value is the exact McNemar test, a
    two-sided binomial test on the discordant pairs (``scipy.stats.binomtest``).
    """
    from scipy import stats

    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired outcomes need the same episodes: {len(x)} against {len(y)}")
    n = len(x)
    a_only, b_only = int(((x == 1) & (y == 0)).sum()), int(((x == 0) & (y == 1)).sum())
    out = {"pairs": n, "a_only": a_only, "b_only": b_only,
           "difference": float((x - y).mean()) if n else None, "ci95": [None, None], "p_mcnemar": None}
    if n == 0:
        return out
    d = x - y
    if np.all(d == d[0]):  # every resample is the same: the interval is the point
        out["ci95"] = [float(d[0]), float(d[0])]
    else:
        res = stats.bootstrap((d,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                              method="percentile", rng=np.random.default_rng(seed))
        out["ci95"] = [float(res.confidence_interval.low), float(res.confidence_interval.high)]
    discordant = a_only + b_only
    out["p_mcnemar"] = float(stats.binomtest(a_only, discordant, 0.5).pvalue) if discordant else 1.0
    return out


def paired_summary(records_a: list[dict], records_b: list[dict], key: str = "manip") -> dict:
    """:func:`paired_difference` of one outcome per task and over all episodes both runs hold."""
    by_a = {episode_key(r): r for r in records_a}
    by_b = {episode_key(r): r for r in records_b}
    common = sorted(set(by_a) & set(by_b))
    out = {"outcome": key, "tasks": {}}
    for task in sorted({k[2] for k in common}):
        ks = [k for k in common if k[2] == task]
        out["tasks"][task] = paired_difference([bool(outcome(by_a[k], key)) for k in ks],
                                               [bool(outcome(by_b[k], key)) for k in ks])
    out["all"] = paired_difference([bool(outcome(by_a[k], key)) for k in common],
                                   [bool(outcome(by_b[k], key)) for k in common])
    return out
