"""The ``ovmm`` command line: one ``main(argv)`` with a sub-command per job."""

from __future__ import annotations

import argparse
import json
import sys

from ovmm.world.layouts import LAYOUTS
from ovmm.world.styles import STYLES


def _cmd_tasks(args: argparse.Namespace) -> int:
    from ovmm.world.kitchen import build_kitchen
    from ovmm.world.tasks import TASKS

    kitchen = build_kitchen(0, 0)
    width = max(len(n) for n in TASKS)
    for name in sorted(TASKS):
        task = TASKS[name](kitchen)
        print(f"{name:<{width}}  {task.example_instruction()!r}")
    return 0


def _cmd_scene(args: argparse.Namespace) -> int:
    from ovmm.world.scene import write_scene

    scene = write_scene(args.task, args.layout, args.style, args.out, seed=args.seed)
    inst = scene["instance"]
    print(f"wrote {args.out}/topdown.png, ego.png, occupancy.png, scene.json "
          f"(target {inst['target']}, instruction {inst['full_instruction']!r})")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from ovmm.runner import run_scenario
    from ovmm.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario, args.set or [])
    except ScenarioError as exc:
        print(f"ovmm run: {exc}", file=sys.stderr)
        return 2
    from ovmm.records import RunDirError

    try:
        run_dir = run_scenario(scenario, args.out, workers=args.workers, executor=args.executor,
                               progress=not args.quiet)
    except RunDirError as exc:
        print(f"ovmm run: {exc}", file=sys.stderr)
        return 2
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"{run_dir}: {summary['episodes']} episodes")
    for task, t in summary["tasks"].items():
        print(f"  {task:<28} nav {_pct(t['nav'])}   manip {_pct(t['manip'])}")
    return 0


def _pct(rate: dict) -> str:
    if rate["rate"] is None:
        return "n/a"
    lo, hi = rate["ci95"]
    return f"{100 * rate['rate']:5.1f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _cmd_replay(args: argparse.Namespace) -> int:
    from ovmm.replay import replay_exact, replay_with

    if args.set:
        result = replay_with(args.episode, args.set)
        print(json.dumps({"recorded": result["recorded"], "replayed": result["replayed"]}, indent=2))
        return 0
    report = replay_exact(args.episode)
    print(json.dumps(report.to_dict(), indent=2))
    if not report.identical:
        where = (f"first divergent event {report.divergent_event}" if report.divergent_event is not None
                 else "final state or outcome differs")
        print(f"ovmm replay: {args.episode} did not replay identically ({where})", file=sys.stderr)
        return 1
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from ovmm.report import write_report

    out = write_report(args.runs, args.out or args.runs[0])
    print((out / "report.md").read_text())
    print(f"wrote {out}/report.md, report.json, report.png")
    return 0


def _cmd_memory_build(args: argparse.Namespace) -> int:
    from nav.memory import build_memory

    memory = build_memory(args.layout, args.style, task=args.task, seed=args.seed,
                          spacing_m=args.spacing, n_headings=args.headings, progress=True)
    path = memory.save(args.out)
    print(f"wrote {len(memory)} views to {path}")
    return 0


def _cmd_demos(args: argparse.Namespace) -> int:
    from manip.demos import generate_demos

    tasks = "all" if args.tasks == "all" else args.tasks.split(",")
    layouts = [int(x) for x in args.layouts.split(",")]
    counts = generate_demos(tasks, layouts, args.per_layout, args.out, seed=args.seed,
                            progress=not args.quiet)
    for cell, (kept, tried) in sorted(counts.items()):
        print(f"  {cell:<34} {kept} demos from {tried} attempts")
    print(f"demonstrations in {args.out}")
    return 0


def _choice_int(valid: list[int], what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value not in valid:
            raise argparse.ArgumentTypeError(f"unknown {what} {text!r}; valid {what}s: {valid}")
        return value

    return parse


def _task_name(text: str) -> str:
    from ovmm.world.tasks import TASKS

    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}; valid tasks: {sorted(TASKS)}")
    return text


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    p = argparse.ArgumentParser(prog="ovmm", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("tasks", help="list the tasks with an example instruction each")
    t.set_defaults(func=_cmd_tasks)
    s = sub.add_parser("scene", help="write top-down, ego and occupancy images of a kitchen")
    s.add_argument("task", type=_task_name)
    s.add_argument("--layout", type=_choice_int(sorted(LAYOUTS), "layout"), default=0)
    s.add_argument("--style", type=_choice_int(sorted(STYLES), "style"), default=0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True)
    s.set_defaults(func=_cmd_scene)

    r = sub.add_parser("run", help="run every episode of a scenario (resumes a finished part)")
    r.add_argument("scenario")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set placer.type=n2m (repeatable)")
    r.add_argument("--workers", type=int, default=1)
    r.add_argument("--executor", default="local", choices=["local", "ray"],
                   help="local processes, or Ray actors (a local Ray instance unless RAY_ADDRESS is set)")
    r.add_argument("--out", default=None, help="run directory (default: <output_dir>/<scenario name>)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_cmd_run)

    rp = sub.add_parser("replay", help="re-simulate a recorded episode exactly, or re-run it from "
                                       "its placement with --set")
    rp.add_argument("episode")
    rp.add_argument("--set", action="append", metavar="KEY=VALUE")
    rp.set_defaults(func=_cmd_replay)

    rep = sub.add_parser("report", help="navigation and manipulation SR of runs, side by side")
    rep.add_argument("runs", nargs="+")
    rep.add_argument("--out", default=None)
    rep.set_defaults(func=_cmd_report)

    dm = sub.add_parser("demos", help="scripted-expert demonstrations in robomimic's HDF5 layout "
                                      "(resumable)")
    dm.add_argument("--tasks", default="all", help="'all' or a comma-separated list")
    dm.add_argument("--layouts", default="0,1,2,3,4")
    dm.add_argument("--per-layout", type=int, required=True)
    dm.add_argument("--seed", type=int, default=0)
    dm.add_argument("--out", required=True)
    dm.add_argument("--quiet", action="store_true")
    dm.set_defaults(func=_cmd_demos)

    mem = sub.add_parser("memory", help="egocentric view memories")
    mem_sub = mem.add_subparsers(dest="memory_command", required=True)
    mb = mem_sub.add_parser("build", help="tour a kitchen and store its views")
    mb.add_argument("--task", type=_task_name, default=None)
    mb.add_argument("--layout", type=_choice_int(sorted(LAYOUTS), "layout"), required=True)
    mb.add_argument("--style", type=_choice_int(sorted(STYLES), "style"), default=0)
    mb.add_argument("--seed", type=int, default=0)
    mb.add_argument("--spacing", type=float, default=0.5, help="tour grid spacing in metres")
    mb.add_argument("--headings", type=int, default=8)
    mb.add_argument("--out", required=True)
    mb.set_defaults(func=_cmd_memory_build)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ovmm`` console script."""
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
