"""``ovmm report``: several runs side by side, laid out like the paper's Table 1.

For each task: manipulation SR, navigation SR (at the placer's pose), placement reachability and
retrieval SR with Wilson 95 % intervals, one column per run (labelled by its placer, and by its
navigator and placement looks too where two runs share a placer; every table names each column's
navigator, and its looks where a run placed more than once), the mean
over tasks, and the failing-stage breakdown. Runs of the same scenario share their episodes, so
each run is also compared with a reference run (the first unless ``reference`` names another)
episode by episode: the paired difference with its bootstrap interval and McNemar's exact p
(:func:`ovmm.metrics.paired_difference`). Written as ``report.md``, ``report.json`` and three
figures, each as PNG and SVG: ``report`` (manipulation and navigation SR per task, one bar per
run), ``stages`` (where the episodes failed: the first failed stage's share per run) and
``placements`` (every placer's pose in its oracle pose's frame, one panel per run, coloured by
manipulation success: how far off, and in which direction, a placer's failures are), and one
``kitchen_<run>`` figure per run (:func:`kitchen_chart`: top-down kitchens, a panel per task and
kitchen, with every episode's start, query, placer and oracle poses over the occupancy map).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ovmm.metrics import paired_summary, summarise
from ovmm.records import read_scenario_json, scan_episodes, warn_damaged
from ovmm.world.geometry import wrap_angles


def _label(run_dir: Path, scenario: dict, taken: dict[str, str]) -> str:
    """The run's column label: its placer.

    A second run of the same placer adds its navigator (and its number of placement looks, where
    more than one) where that differs from every earlier run of the placer, and its folder
    otherwise (``taken``: label -> that description, updated).
    """
    base = scenario.get("placer", {}).get("type", run_dir.name)
    looks = _looks(scenario)
    nav = _navigator(scenario) + ("" if looks == 1 else f", {looks} looks")
    same_placer = {n for lb, n in taken.items() if lb == base or lb.startswith(f"{base} ")}
    candidates = [base, *([f"{base} [{nav}]"] if nav not in same_placer else []), f"{base} ({run_dir.name})"]
    label = next((lb for lb in candidates if lb not in taken), f"{base} ({run_dir})")
    taken[label] = nav
    return label


def _navigator(scenario: dict) -> str:
    return str(scenario.get("navigator", {}).get("type", "?"))


def _looks(scenario: dict) -> int:
    """Placements per episode (``placement.looks``; runs written before it had one)."""
    return int(scenario.get("placement", {}).get("looks", 1))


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
    columns, taken, records = {}, {}, {}
    for rd in run_dirs:
        rd = Path(rd)
        scenario = read_scenario_json(rd)
        label = _label(rd, scenario, taken)
        intact, damaged = scan_episodes(rd)
        warn_damaged(rd, damaged)
        records[label] = [intact[i] for i in sorted(intact)]
        columns[label] = {"run_dir": str(rd), "scenario": scenario.get("name"),
                          "navigator": _navigator(scenario), "looks": _looks(scenario),
                          "summary": summarise(records[label]),
                          "placements": _placements(records[label]),
                          "episode_poses": _episode_poses(records[label]),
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


def _placements(records: list[dict]) -> list[dict]:
    """Each placed episode's pose in its oracle pose's frame (x forward, y left) and its outcome."""
    out = []
    for r in records:
        place = r.get("stages", {}).get("place", {})
        pred, oracle = place.get("predicted_pose"), place.get("oracle_pose")
        if not pred or not oracle:
            continue
        dx, dy = pred["x_m"] - oracle["x_m"], pred["y_m"] - oracle["y_m"]
        c, s = np.cos(oracle["heading_rad"]), np.sin(oracle["heading_rad"])
        dh = wrap_angles(pred["heading_rad"] - oracle["heading_rad"])
        out.append({"task": r["task"], "forward_m": float(c * dx + s * dy), "left_m": float(-s * dx + c * dy),
                    "heading_rad": float(dh), "manip_success": bool(r["manip_success"]),
                    "nav_success": bool(r["nav_success"])})
    return out


def _episode_poses(records: list[dict]) -> list[dict]:
    """Each episode's world-frame poses and outcome, with its scene, for the top-down kitchen figure.

    Poses: start, the navigator's query pose, the placer's and the oracle's; the scene: layout,
    style and the joints the episode opened.
    """
    out = []
    for r in records:
        stages = r.get("stages", {})
        place = stages.get("place", {})
        out.append({"task": r["task"], "layout": int(r["layout"]), "style": int(r.get("style", 0)),
                    "target": r.get("target"),
                    "initial_joints": dict(r.get("instance", {}).get("initial_joints", {})),
                    "start": r.get("start_pose"), "query": stages.get("nav", {}).get("query_pose"),
                    "predicted": place.get("predicted_pose"), "oracle": place.get("oracle_pose"),
                    "reachable": bool(r.get("placement_reachable")),
                    "manip_success": bool(r.get("manip_success"))})
    return out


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
        if any(c.get("looks", 1) != 1 for c in columns.values()):
            lines.append("| *looks* | " + " | ".join(str(c.get("looks", 1)) for c in columns.values()) + " |")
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
    for key, title in (("first_failed_stage", "First failing stage (episodes)"),
                       ("unmet_conditions", "Failed manipulations: unmet sub-conditions (episodes)")):
        lines += [f"### {title}", "", "| task | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
        for t in tasks:
            counted = [c["summary"]["tasks"].get(t, {}).get(key, {}) for c in columns.values()]
            lines.append(f"| {t} | " + " | ".join(", ".join(f"{k}: {v}" for k, v in n.items()) or "-"
                                                   for n in counted) + " |")
        lines.append("")
    return "\n".join(lines)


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
                   yerr=np.clip(np.nan_to_num([mid - lo, hi - mid]), 0, None).tolist(), capsize=2)
        ax.set_xticks(x, tasks, rotation=25, ha="right")
        ax.set_ylim(0, 100)
        ax.set_title(f"{title}, Wilson 95 % interval")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("%")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=min(len(names), 6), fontsize="small")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def stage_chart(columns: dict, path: str | Path) -> None:
    """Share of episodes by first failed stage (success: none), one stacked bar per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = ("none", "nav", "place", "plan", "follow", "manip", "sim", "worker")
    counts = {}
    for label, c in columns.items():
        total: dict[str, int] = {}
        for t in c["summary"]["tasks"].values():
            for stage, n in t.get("first_failed_stage", {}).items():
                total[stage] = total.get(stage, 0) + n
        counts[label] = total
    stages = [s for s in order if any(s in v for v in counts.values())]
    stages += sorted({s for v in counts.values() for s in v} - set(stages))
    labels = list(columns)
    fig, ax = plt.subplots(figsize=(8.0, 0.6 * len(labels) + 1.6), constrained_layout=True)
    left = np.zeros(len(labels))
    for stage in stages:
        share = np.array([100 * counts[lb].get(stage, 0) / max(1, sum(counts[lb].values())) for lb in labels])
        ax.barh(labels, share, left=left, label="succeeded" if stage == "none" else f"failed at {stage}")
        left += share
    ax.set_xlim(0, 100)
    ax.set_xlabel("% of episodes")
    ax.set_title("where the episodes ended: the first failed stage")
    ax.invert_yaxis()
    fig.legend(loc="outside lower center", ncols=min(len(stages), 5), fontsize="small")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def placement_chart(columns: dict, path: str | Path) -> None:
    """Every placed pose in its oracle pose's frame, one panel per run; heading as a short arrow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [lb for lb in columns if columns[lb]["placements"]]
    if not labels:
        return
    n = len(labels)
    fig, axes = plt.subplots(1, n, figsize=(max(6.0, 3.4 * n), 4.4), squeeze=False, sharex=True, sharey=True,
                             constrained_layout=True)
    for ax, label in zip(axes[0], labels, strict=True):
        pts = columns[label]["placements"]
        for ok, colour, name in ((True, "tab:green", "manipulation succeeded"), (False, "tab:red", "failed")):
            sel = [q for q in pts if q["manip_success"] == ok]
            if not sel:
                continue
            y = np.array([q["left_m"] for q in sel])
            x = np.array([q["forward_m"] for q in sel])
            h = np.array([q["heading_rad"] for q in sel])
            # Plotted with the oracle facing up the page: left is left, forward is up.
            ax.quiver(-y, x, -np.sin(h), np.cos(h), color=colour, angles="xy", scale_units="xy", scale=12,
                      width=0.006, label=name)
            ax.scatter(-y, x, s=10, color=colour)
        ax.scatter([0], [0], marker="*", s=120, color="black", label="oracle pose")
        ax.set_title(f"{label} (n={len(pts)})", fontsize="medium")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("right of the oracle (m)")
    axes[0][0].set_ylabel("forward of the oracle (m)")
    lim = max(0.3, min(1.5, max(max(abs(q["forward_m"]), abs(q["left_m"])) for lb in labels
                                 for q in columns[lb]["placements"]) + 0.05))
    axes[0][0].set_xlim(-lim, lim)
    axes[0][0].set_ylim(-lim, lim)
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=3, fontsize="small")
    fig.suptitle("placer poses in the oracle pose's frame (beyond the axes: clipped)", fontsize="medium")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _xyh(poses: list[dict]) -> np.ndarray:
    return np.array([[p["x_m"], p["y_m"], p["heading_rad"]] for p in poses]).reshape(-1, 3)


def _arrows(ax, poses: list[dict], length_m: float, **style) -> None:
    """Poses as arrows of ``length_m`` along their heading, from their position."""
    if not poses:
        return
    xyh = _xyh(poses)
    ax.quiver(xyh[:, 0], xyh[:, 1], np.cos(xyh[:, 2]), np.sin(xyh[:, 2]), angles="xy", scale_units="xy",
              scale=1.0 / length_m, width=0.012, headwidth=3.5, headlength=4, zorder=4, **style)


def kitchen_chart(label: str, episodes: list[dict], path: str | Path) -> bool:
    """Top-down kitchen panels of one run, a row per task and a panel per kitchen (layout, style).

    Each panel is the kitchen's occupancy map (the base's obstacles, with every drawer and door
    the panel's episodes opened) in world metres, and for every episode: the start pose (grey
    dot), the navigator's query pose (blue arrow), the placer's pose (green arrow where the
    manipulation succeeded, red where it failed, a red cross where the pose was unreachable),
    the oracle pose (black star with its heading) and a thin line start -> query -> placer.
    Returns False (and writes nothing) when no episode has a placer pose.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ovmm.world.kitchen import build_kitchen

    placed = [e for e in episodes if e["predicted"] and e["oracle"]]
    if not placed:
        return False
    tasks = sorted({e["task"] for e in placed})
    scenes = {t: sorted({(e["layout"], e["style"]) for e in placed if e["task"] == t}) for t in tasks}
    ncols = max(len(v) for v in scenes.values())
    fig, axes = plt.subplots(len(tasks), ncols, figsize=(2.9 * ncols, 3.3 * len(tasks) + 0.9),
                             squeeze=False, constrained_layout=True)
    for ax in axes.ravel():
        ax.set_axis_off()
    for row, task in enumerate(tasks):
        for col, (layout, style) in enumerate(scenes[task]):
            ax = axes[row][col]
            ax.set_axis_on()
            eps = [e for e in placed if e["task"] == task and (e["layout"], e["style"]) == (layout, style)]
            kitchen = build_kitchen(layout, style)  # cached by (layout, style)
            joints = {tuple(sorted(e["initial_joints"].items())) for e in eps}
            maps = [kitchen.occupancy_with_open(dict(j)) for j in joints]
            grid = np.logical_or.reduce([m.grid for m in maps])
            x0, x1, y0, y1 = maps[0].bounds_m
            ax.imshow(grid, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", vmin=0, vmax=1.4,
                      interpolation="nearest", zorder=0)
            for e in eps:
                chain = [p for p in (e["start"], e["query"], e["predicted"]) if p]
                xy = _xyh(chain)
                ax.plot(xy[:, 0], xy[:, 1], color="0.55", lw=0.5, zorder=1)
            ax.scatter(*_xyh([e["start"] for e in eps if e["start"]])[:, :2].T, s=6, color="0.45", zorder=2)
            _arrows(ax, [e["query"] for e in eps if e["query"]], 0.22, color="tab:blue")
            for ok, colour in ((True, "tab:green"), (False, "tab:red")):
                _arrows(ax, [e["predicted"] for e in eps if e["reachable"] and e["manip_success"] == ok],
                        0.3, color=colour)
            unreachable = _xyh([e["predicted"] for e in eps if not e["reachable"]])
            ax.scatter(unreachable[:, 0], unreachable[:, 1], marker="x", s=30, color="tab:red", zorder=5)
            oracles = list({json.dumps(e["oracle"], sort_keys=True): e["oracle"] for e in eps}.values())
            ax.scatter(*_xyh(oracles)[:, :2].T, marker="*", s=70, color="black", zorder=6)
            _arrows(ax, oracles, 0.3, color="black")
            # Zoom on the episodes (start to placement), at least 2.5 m wide, inside the room.
            shown = [p for e in eps for p in (e["start"], e["query"], e["predicted"], e["oracle"]) if p]
            pts = _xyh(shown)[:, :2]
            centre, half = (pts.min(0) + pts.max(0)) / 2, max(1.25, (pts.max(0) - pts.min(0)).max() / 2 + 0.4)
            ax.set_xlim(max(x0, centre[0] - half), min(x1, centre[0] + half))
            ax.set_ylim(max(y0, centre[1] - half), min(y1, centre[1] + half))
            ax.set_aspect("equal")
            wins = sum(e["manip_success"] for e in eps)
            ax.set_title(f"{task}\nlayout {layout}, style {style}: {wins}/{len(eps)}", fontsize="small")
            ax.tick_params(labelsize="x-small")
    handles = [
        plt.Line2D([], [], marker="o", ls="", color="0.45", markersize=3, label="start"),
        plt.Line2D([], [], marker=">", ls="", color="tab:blue", label="navigator's query pose"),
        plt.Line2D([], [], marker=">", ls="", color="tab:green", label="placer's pose, succeeded"),
        plt.Line2D([], [], marker=">", ls="", color="tab:red", label="placer's pose, failed"),
        plt.Line2D([], [], marker="x", ls="", color="tab:red", label="placer's pose, unreachable"),
        plt.Line2D([], [], marker="*", ls="", color="black", markersize=9, label="oracle pose"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize="small")
    fig.suptitle(f"{label}: top-down, world metres (grey: the base's obstacles)", fontsize="medium")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def kitchen_file_stem(label: str) -> str:
    """``kitchen_<label>`` with the label's spaces and brackets made file-safe."""
    return "kitchen_" + re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_")


#: The figures ``write_report`` draws, by file stem.
FIGURES = {"report": bar_chart, "stages": stage_chart, "placements": placement_chart}


def write_report(run_dirs: list[str | Path], out_dir: str | Path, reference: str | None = None) -> Path:
    """Write report.md, report.json and the :data:`FIGURES` (PNG and SVG) into ``out_dir``."""
    columns = build_report(run_dirs, reference)  # first: a bad run directory leaves nothing behind
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(columns, indent=2))
    (out / "report.md").write_text(markdown(columns))
    for stem, draw in FIGURES.items():
        for suffix in ("png", "svg"):
            draw(columns, out / f"{stem}.{suffix}")
    for label, column in columns.items():  # one top-down figure per run
        for suffix in ("png", "svg"):
            kitchen_chart(label, column["episode_poses"], out / f"{kitchen_file_stem(label)}.{suffix}")
    return out
