"""Success-rate statistics: Wilson score intervals and per-task aggregation of episode records."""

from __future__ import annotations

import math
from collections import defaultdict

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


def summarise(records: list[dict]) -> dict:
    """Navigation and manipulation success per task and overall, plus failing-stage counts.

    The overall figures are means over tasks (each task weighted equally, as in the paper's
    tables), with the pooled Wilson interval of all episodes alongside.
    """
    by_task: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        by_task[r["task"]].append(r)
    tasks = {}
    for task, rs in sorted(by_task.items()):
        n = len(rs)
        failed: dict[str, int] = defaultdict(int)
        for r in rs:
            failed[r.get("first_failed_stage") or "none"] += 1
        tasks[task] = {
            "episodes": n,
            "nav": rate(sum(bool(r["nav_success"]) for r in rs), n),
            "manip": rate(sum(bool(r["manip_success"]) for r in rs), n),
            "first_failed_stage": dict(sorted(failed.items())),
        }
    n_all = len(records)
    mean = {}
    for key in ("nav", "manip"):
        rates = [t[key]["rate"] for t in tasks.values() if t[key]["rate"] is not None]
        pooled = rate(sum(bool(r[f"{key}_success"]) for r in records), n_all)
        mean[key] = {"mean_over_tasks": sum(rates) / len(rates) if rates else None,
                     "pooled": pooled}
    return {"episodes": n_all, "tasks": tasks, "mean": mean}
