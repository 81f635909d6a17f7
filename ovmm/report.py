"""``ovmm report``: several runs side by side, laid out like the paper's Table 1.

For each task: manipulation SR, navigation SR (at the placer's pose), placement reachability and
retrieval SR with Wilson 95 % intervals, one column per run (labelled by its placer, and by its
navigator too where two runs share a placer; every table names each column's navigator), the mean
over tasks, and the failing-stage breakdown. Runs of the same scenario share their episodes, so
each run is also compared with a reference run (the first unless ``reference`` names another)
episode by episode: the paired difference with its bootstrap interval and McNemar's exact p
(:func:`ovmm.metrics.paired_difference`). Written as ``report.md``, ``report.json`` and a bar
chart ``report.png``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ovmm.metrics import paired_summary, summarise
from ovmm.records import read_scenario_json, scan_episodes, warn_damaged


def _label(run_dir: Path, scenario: dict, taken: set[str]) -> str:
    """The run's placer; a second run of the same placer adds its navigator, then its folder."""
    base = scenario.get("placer", {}).get("type", run_dir.name)
    for label in (base, f"{base} [{_navigator(scenario)}]", f"{base} ({run_dir.name})"):
        if label not in taken:
            break
    taken.add(label)
    return label


def _navigator(scenario: dict) -> str:
    return str(scenario.get("navigator", {}).get("type", "?"))


def _fmt(rate: dict) -> str:
    if rate["rate"] is None:
        return "n/a"
    lo, hi = rate["ci95"]
    return f"{100 * rate['rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] (n={rate['trials']})"


def build_report(run_dirs: list[str | Path], reference: str | None = None) -> dict:
    """Summaries of several runs keyed by column label, each with its paired difference to the reference.

    ``reference`` is a column label or run directory (default: the first run); an unknown one is
    an error listing the labels.
    """
    columns, taken, records = {}, set(), {}
    for rd in run_dirs:
        rd = Path(rd)
        scenario = read_scenario_json(rd)
        label = _label(rd, scenario, taken)
        intact, damaged = scan_episodes(rd)
        warn_damaged(rd, damaged)
        records[label] = [intact[i] for i in sorted(intact)]
        columns[label] = {"run_dir": str(rd), "scenario": scenario.get("name"),
                          "navigator": _navigator(scenario),
                          "summary": summarise(records[label]),
                          "skipped_damaged": {str(i): p for i, p in damaged.items()}}
    labels = list(columns)
    if reference is None:
        ref = labels[0]
    else:
        matches = [lb for lb in labels
                   if reference in (lb, columns[lb]["run_dir"], Path(columns[lb]["run_dir"]).name)]
        if not matches:
            raise ValueError(f"--reference {reference!r} is none of the runs; use one of {labels}")
        ref = matches[0]
    for label in labels:
        columns[label]["reference"] = ref
        if label != ref:
            columns[label]["paired_vs_reference"] = {
                key: paired_summary(records[label], records[ref], key) for key in ("manip", "nav")}
    return columns


def _fmt_diff(d: dict) -> str:
    if not d["pairs"]:
        return "no shared episodes"
    lo, hi = d["ci95"]
    return (f"{100 * d['difference']:+.0f} [{100 * lo:+.0f}, {100 * hi:+.0f}] "
            f"(p={d['p_mcnemar']:.3g}, n={d['pairs']})")


def markdown(columns: dict) -> str:
    """The report as markdown tables."""
    labels = list(columns)
    tasks = sorted({t for c in columns.values() for t in c["summary"]["tasks"]})
    lines = []
    for key, title in (("manip", "Manipulation SR (%)"),
                       ("nav", "Navigation SR (%): the placer's pose reached, target visible from it"),
                       ("reachable", "Placement reachable (%): an exact plan to the placer's pose"),
                       ("retrieval", "Retrieval SR (%): the navigator's view shows the target")):
        lines += [f"### {title}, Wilson 95 % interval", "", "| task | " + " | ".join(labels) + " |",
                  "|---|" + "---|" * len(labels),
                  "| *navigator* | " + " | ".join(c.get("navigator", "?") for c in columns.values()) + " |"]
        for t in tasks:
            cells = [_fmt(c["summary"]["tasks"][t][key]) if key in c["summary"]["tasks"].get(t, {}) else "-"
                     for c in columns.values()]
            lines.append(f"| {t} | " + " | ".join(cells) + " |")
        means = []
        for c in columns.values():
            m = c["summary"]["mean"].get(key, {"mean_over_tasks": None})
            means.append("n/a" if m["mean_over_tasks"] is None else
                         f"{100 * m['mean_over_tasks']:.0f} (pooled {_fmt(m['pooled'])})")
        lines += ["| **mean** | " + " | ".join(means) + " |", ""]
    compared = [lb for lb in labels if "paired_vs_reference" in columns[lb]]
    if compared:
        ref = columns[compared[0]]["reference"]
        for key, title in (("manip", "manipulation"), ("nav", "navigation")):
            lines += [f"### Paired difference in {title} SR to {ref} (points), bootstrap 95 % interval, "
                      "McNemar exact p", "",
                      "| task | " + " | ".join(f"{lb} − {ref}" for lb in compared) + " |",
                      "|---|" + "---|" * len(compared)]
            tasks_p = sorted({t for lb in compared for t in columns[lb]["paired_vs_reference"][key]["tasks"]})
            for t in tasks_p:
                cells = [_fmt_diff(columns[lb]["paired_vs_reference"][key]["tasks"][t])
                         if t in columns[lb]["paired_vs_reference"][key]["tasks"] else "-" for lb in compared]
                lines.append(f"| {t} | " + " | ".join(cells) + " |")
            lines += ["| **all episodes** | " + " | ".join(
                _fmt_diff(columns[lb]["paired_vs_reference"][key]["all"]) for lb in compared) + " |", ""]
    for label, c in columns.items():
        if c.get("skipped_damaged"):
            lines += [f"**{label}: {len(c['skipped_damaged'])} damaged episode(s) skipped, not counted:** "
                      + "; ".join(f"{i}: {p}" for i, p in c["skipped_damaged"].items()), ""]
    lines += ["### First failing stage (episodes)", "", "| task | " + " | ".join(labels) + " |",
              "|---|" + "---|" * len(labels)]
    for t in tasks:
        cells = []
        for c in columns.values():
            stages = c["summary"]["tasks"].get(t, {}).get("first_failed_stage", {})
            cells.append(", ".join(f"{k}: {v}" for k, v in stages.items()) or "-")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def bar_chart(columns: dict, path: str | Path) -> None:
    """Manipulation and navigation SR per task, one bar per run, Wilson intervals as whiskers (matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    tasks = sorted({t for c in columns.values() for t in c["summary"]["tasks"]})
    labels = list(columns)
    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 1.6 * len(tasks) * 2), 4.8), sharey=True,
                             constrained_layout=True)
    width = 0.8 / max(1, len(labels))
    x = np.arange(len(tasks))
    panels = (("manip", "manipulation SR"), ("nav", "navigation SR (at the placer's pose)"))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for j, label in enumerate(labels):
            rates = [columns[label]["summary"]["tasks"].get(t, {}).get(key) for t in tasks]
            mid = np.array([100 * r["rate"] if r and r["rate"] is not None else np.nan for r in rates])
            lo = np.array([100 * r["ci95"][0] if r else np.nan for r in rates])
            hi = np.array([100 * r["ci95"][1] if r else np.nan for r in rates])
            ax.bar(x + (j - (len(labels) - 1) / 2) * width, mid, width, label=label,
                   yerr=np.clip(np.nan_to_num([mid - lo, hi - mid]), 0, None), capsize=2)
        ax.set_xticks(x, tasks, rotation=25, ha="right")
        ax.set_ylim(0, 100)
        ax.set_title(f"{title}, Wilson 95 % interval")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("%")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=min(len(names), 6), fontsize="small")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(run_dirs: list[str | Path], out_dir: str | Path, reference: str | None = None) -> Path:
    """Write report.md, report.json and report.png into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    columns = build_report(run_dirs, reference)
    (out / "report.json").write_text(json.dumps(columns, indent=2))
    (out / "report.md").write_text(markdown(columns))
    bar_chart(columns, out / "report.png")
    return out
