"""The ``ovmm`` command line: one ``main(argv)`` with a sub-command per job."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path

from manip.settings import LANGUAGE_MODES
from ovmm.bootstrap import prepare_process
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
    from ovmm.scenario import load_scenario

    scenario = load_scenario(args.scenario, args.set or [])
    run_dir = run_scenario(scenario, args.out, workers=args.workers, executor=args.executor,
                           progress=not args.quiet)
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"{run_dir}: {summary['episodes']} episodes")
    for task, t in summary["tasks"].items():
        retrieval = f"retrieval {_pct(t['retrieval'])}   " if t["retrieval"]["trials"] else ""
        print(f"  {task:<28} {retrieval}reachable {_pct(t['reachable'])}   nav {_pct(t['nav'])}   "
              f"manip {_pct(t['manip'])}")
    return 0


#: The scenario whose stages ``ovmm try`` uses unless told otherwise: the main job.
TRY_BASE_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "disambig_three.yaml"


def _cmd_try(args: argparse.Namespace) -> int:
    import time

    from ovmm.records import read_records
    from ovmm.runner import run_scenario
    from ovmm.scenario import load_scenario

    user = {"text": args.instruction, "target": args.target}
    overrides = [f"name=try_{args.task}", f"tasks=[{args.task}]", f"layouts=[{args.layout}]",
                 f"styles=[{args.style}]", "episodes=1", f"seed={args.seed}", "record.rerun=true",
                 f"instructions=[{json.dumps(user)}]", *(args.set or [])]
    scenario = load_scenario(args.scenario, overrides)
    out = Path(args.out) if args.out else Path(scenario.output_dir) / "try" / time.strftime("%Y%m%d-%H%M%S")
    run_dir = run_scenario(scenario, out, workers=1, progress=False)
    r = read_records(run_dir)[0]
    st = r["stages"]
    print(f"{r['task']} layout {r['layout']} style {r['style']}: {r['instruction']!r} -> target "
          f"{r['target']}")
    nav = st.get("nav", {})
    print(f"  navigate  {nav.get('type')}: status {nav.get('status')}"
          + (f", retrieved view {nav['view_index']} (score {nav['score']:.3f}), shows the target: "
             f"{r.get('retrieval_success')}" if "view_index" in nav else "")
          + (f", parsed {nav['parsed_instruction']!r}" if nav.get("parsed_instruction") else ""))
    if "place" in st:
        p, info = st["place"], st["place"].get("info", {})
        pose = p["predicted_pose"]
        print(f"  place     {p['type']}: ({pose['x_m']:.2f}, {pose['y_m']:.2f}, {pose['heading_rad']:.3f}), "
              f"{100 * p['position_error_m']:.1f} cm / {math.degrees(p['heading_error_rad']):.1f} deg "
              "from the "
              f"oracle, moved {100 * info.get('goal_moved_m', 0.0):.1f} cm out of collision, "
              f"{p['timings_ms'].get('total', 0.0):.0f} ms")
    if "plan" in st:
        print(f"  plan      {st['plan']['status']} ({st['plan']['reason']}); "
              f"reachable: {r['placement_reachable']}")
    if "follow" in st:
        print(f"  drive     {st['follow']['status']}; target visible there: "
              f"{nav.get('target_visible_at_reached_pose')}; navigation success: {r['nav_success']}")
    if "manip" in st:
        m = st["manip"]
        print(f"  manip     {m['type']}: success {m['success']} after {m['steps']} steps")
    print(f"first failed stage: {r['first_failed_stage']}; recording: "
          f"{run_dir / 'episodes' / '0000' / 'episode.rrd'} (rerun FILE)")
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

    out = write_report(args.runs, args.out or args.runs[0], args.reference)
    print((out / "report.md").read_text())
    print(f"wrote {out}/report.md, report.json and the figures report, stages, placements and kitchen_<run> "
          "(.png, .svg)")
    return 0


def _cmd_memory_build(args: argparse.Namespace) -> int:
    from nav.memory import build_memory

    memory = build_memory(args.layout, args.style, task=args.task, seed=args.seed,
                          spacing_m=args.spacing, n_headings=args.headings, progress=True, arm=args.arm,
                          antialias=args.antialias)
    path = memory.save(args.out)
    print(f"wrote {len(memory)} views to {path}")
    return 0


def _cmd_demos(args: argparse.Namespace) -> int:
    from manip.demos import generate_demos

    tasks = "all" if args.tasks == "all" else args.tasks.split(",")
    layouts = [int(x) for x in args.layouts.split(",")]
    noise = None
    if args.noise_pos_std or args.noise_rot_std:
        from manip.experts import ActionNoise

        noise = ActionNoise(args.noise_pos_std, args.noise_rot_std)
    counts = generate_demos(tasks, layouts, args.per_layout, args.out, seed=args.seed,
                            progress=not args.quiet, noise=noise)
    for cell, (kept, tried) in sorted(counts.items()):
        print(f"  {cell:<34} {kept} demos from {tried} attempts")
    print(f"demonstrations in {args.out}")
    return 0


_POLICY = "artifacts/policy/bc_transformer.pt"


#: Sub-commands that hand the rest of the command line to a module's own ``main(argv)``.
PASSTHROUGH = {
    ("data", "placement"): "moflo.data",
    ("data", "rollouts"): "manip.rollouts",
    ("data", "merge"): "moflo.corpus",
    ("train", "placer"): "moflo.train",
    ("train", "pointbert"): "moflo.pretrain",
    ("train", "retriever"): "nav.train_retriever",
    ("data", "retriever"): "nav.retriever_data",
    ("data", "mobipi"): "moflo.mobipi",
    ("eval", "placer"): "moflo.evaluate",
    ("bench", "placers"): "benchmarks/placers.py",
    ("bench", "nav"): "benchmarks/nav.py",
    ("bench", "retrieval"): "benchmarks/retrieval_accuracy.py",
    ("bench", "soak"): "benchmarks/soak.py",
}


def _run_passthrough(target: str, argv: list[str]) -> int:
    import importlib
    import importlib.util
    from pathlib import Path

    if target.endswith(".py"):  # benchmarks are scripts beside the packages, not a package
        path = Path(__file__).resolve().parents[1] / target
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        prepare_process()  # data and training jobs render and embed text
        module = importlib.import_module(target)
    return int(module.main(argv) or 0)


def _cmd_train_policy(args: argparse.Namespace) -> int:
    from manip.bc.train import train_policy

    if not args.quiet:  # the epochs' lines
        logging.getLogger("manip").setLevel(logging.INFO)
    summary = train_policy(args.config, args.demos, args.out, progress=not args.quiet)
    print(json.dumps(summary, indent=2, default=str))
    return 0


def _cmd_eval_policy(args: argparse.Namespace) -> int:
    from manip.bc.evaluate import evaluate_policy

    prepare_process()

    result = evaluate_policy(args.checkpoint, args.task, args.episodes,
                             layouts=[int(x) for x in args.layouts.split(",")], seed=args.seed,
                             pool=args.pool, out_path=args.out, style=args.style,
                             language=args.language)
    print(json.dumps(result, indent=2, default=str))
    return 0


def _cmd_basin(args: argparse.Namespace) -> int:
    from manip.basin import basin

    prepare_process()
    logging.getLogger("manip").setLevel(logging.INFO)  # a line per heading
    result = basin(args.task, args.layout, args.checkpoint, args.out, spacing_m=args.spacing,
                   extent_m=args.extent, headings_deg=tuple(float(h) for h in args.headings.split(",")),
                   episodes_per_cell=args.episodes_per_cell, progress=True)
    print(json.dumps({k: v for k, v in result.items() if k != "cells"}, indent=2, default=str))
    return 0


def _cmd_basin_share(args: argparse.Namespace) -> int:
    from manip.basin_share import HEADING_TOL_DEG, basin_shares, load_basins
    from ovmm.records import read_records

    basins = load_basins(args.basins)
    tol = HEADING_TOL_DEG if args.heading_tol is None else args.heading_tol
    for run in args.runs:
        if not (Path(run) / "episodes").is_dir():
            raise SystemExit(f"{run}: not a run directory (no episodes/ folder)")
        shares = basin_shares(read_records(Path(run)), basins, heading_tol_deg=tol)
        print(json.dumps({"run": str(run), "heading_tol_deg": tol, "tasks": shares}, indent=2))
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
    p.add_argument("--verbose", action="store_true",
                   help="show what the libraries say (robosuite's notes, progress bars); quiet by default")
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

    tr = sub.add_parser("try", help="one episode with an instruction you write, through every stage")
    tr.add_argument("task", type=_task_name)
    tr.add_argument("--layout", type=_choice_int(sorted(LAYOUTS), "layout"), required=True)
    tr.add_argument("--style", type=_choice_int(sorted(STYLES), "style"), default=0)
    tr.add_argument("--instruction", required=True,
                    help='what the robot is told, e.g. "shut the middle drawer"')
    tr.add_argument("--target", default=None,
                    help="the fixture the instruction names (a fixture name, or left / middle / right on the "
                         "disambiguation tasks); success is judged against it")
    tr.add_argument("--seed", type=int, default=0, help="episode seed (fixture start states, start pose)")
    tr.add_argument("--scenario", default=str(TRY_BASE_SCENARIO),
                    help="scenario whose stages to use (default: the main job's)")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scenario field")
    tr.add_argument("--out", default=None, help="run directory (default: runs/try/<time>)")
    tr.set_defaults(func=_cmd_try)

    r = sub.add_parser("run", help="run every episode of a scenario (resumes a finished part)")
    r.add_argument("scenario")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set placer.type=n2m (repeatable)")
    r.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)),
                   help="episode worker processes (default: the cores this process may use)")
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
    rep.add_argument("--reference", default=None,
                     help="run (its column label or directory) the others are paired against; "
                     "default the first")
    rep.set_defaults(func=_cmd_report)

    dm = sub.add_parser("demos", help="scripted-expert demonstrations in robomimic's HDF5 layout "
                                      "(resumable)")
    dm.add_argument("--tasks", default="all", help="'all' or a comma-separated list")
    dm.add_argument("--layouts", default="0,1,2,3,4")
    dm.add_argument("--per-layout", type=int, required=True)
    dm.add_argument("--seed", type=int, default=0)
    dm.add_argument("--out", required=True)
    dm.add_argument("--noise-pos-std", type=float, default=0.0,
                    help="DART: std of the noise on executed position inputs (1 = 0.05 m)")
    dm.add_argument("--noise-rot-std", type=float, default=0.0,
                    help="DART: std of the noise on executed rotation inputs (1 = 0.5 rad)")
    dm.add_argument("--quiet", action="store_true")
    dm.set_defaults(func=_cmd_demos)

    def passthrough(parent, name: str, module: str, help_text: str) -> None:
        # listed for --help only: main() hands these to the module before parsing
        parent.add_parser(name, help=f"{help_text} ({module})")

    data = sub.add_parser("data", help="training data for the placers")
    data_sub = data.add_subparsers(dest="data_command", required=True)
    passthrough(data_sub, "placement", "moflo.data", "render placement tuples (see --help)")
    passthrough(data_sub, "rollouts", "manip.rollouts", "the fixed policy from poses around each oracle")
    passthrough(data_sub, "merge", "moflo.corpus", "one placement corpus from several (OUT IN IN ...)")
    passthrough(data_sub, "retriever", "nav.retriever_data", "render the learned retriever's training scenes")
    passthrough(data_sub, "mobipi", "moflo.mobipi", "the mobipi placer's reference frames (demo starts)")

    train = sub.add_parser("train", help="train a placer, Point-BERT or the policy")
    train_sub = train.add_subparsers(dest="train_command", required=True)
    passthrough(train_sub, "placer", "moflo.train", "MoFlo and the learned baselines (see --help)")
    passthrough(train_sub, "pointbert", "moflo.pretrain", "masked-point pretraining (see --help)")
    passthrough(train_sub, "retriever", "nav.train_retriever", "the learned retriever (see --help)")
    tp = train_sub.add_parser("policy", help="the bc-transformer (resumes from the last checkpoint)")
    tp.add_argument("--config", default="cpu_small", help="a config name or a YAML file")
    tp.add_argument("--demos", default="data/demos.hdf5")
    tp.add_argument("--out", default="runs/bc/cpu_small")
    tp.add_argument("--quiet", action="store_true")
    tp.set_defaults(func=_cmd_train_policy)

    ev = sub.add_parser("eval", help="evaluate a placer or the policy")
    ev_sub = ev.add_subparsers(dest="eval_command", required=True)
    passthrough(ev_sub, "placer", "moflo.evaluate", "placement errors per task (see --help)")
    ep = ev_sub.add_parser("policy", help="policy success from the oracle pose (seeded, JSON out)")
    ep.add_argument("--task", type=_task_name, required=True)
    ep.add_argument("--episodes", type=int, default=20)
    ep.add_argument("--checkpoint", default=_POLICY)
    ep.add_argument("--layouts", default="0,1,2,3,4")
    ep.add_argument("--seed", type=int, default=0)
    ep.add_argument("--pool", default="train", choices=["train", "heldout"])
    ep.add_argument("--style", type=_choice_int(sorted(STYLES), "style"), default=0)
    ep.add_argument("--language", default=LANGUAGE_MODES[0], choices=LANGUAGE_MODES,
                    help="act under the nearest training phrasing (default) or the raw instruction")
    ep.add_argument("--out", default=None)
    ep.set_defaults(func=_cmd_eval_policy)

    bs = sub.add_parser("basin", help="the policy's success rate on a grid of base-pose offsets")
    bs.add_argument("--task", type=_task_name, required=True)
    bs.add_argument("--layout", type=_choice_int(sorted(LAYOUTS), "layout"), default=0)
    bs.add_argument("--checkpoint", default=_POLICY)
    bs.add_argument("--spacing", type=float, default=0.1)
    bs.add_argument("--extent", type=float, default=0.4)
    bs.add_argument("--headings", default="-15,0,15", help="heading offsets in degrees")
    bs.add_argument("--episodes-per-cell", type=int, default=1)
    bs.add_argument("--out", required=True)
    bs.set_defaults(func=_cmd_basin)

    bsh = sub.add_parser("basin-share", help="which share of a run's placements fall inside the "
                         "policy's basins, and the success inside and outside")
    bsh.add_argument("runs", nargs="+", help="run directories")
    bsh.add_argument("--basins", default="artifacts/policy/basin", help="a folder of basin.json files")
    bsh.add_argument("--heading-tol", type=float, default=None,
                     help="degrees from the nearest measured heading still counted inside (default 7.5)")
    bsh.set_defaults(func=_cmd_basin_share)

    bench = sub.add_parser("bench", help="speed benchmarks")
    bench_sub = bench.add_subparsers(dest="bench_command", required=True)
    passthrough(bench_sub, "placers", "benchmarks.placers", "ms per decision for every placer")
    passthrough(bench_sub, "nav", "benchmarks.nav", "planning, following and retrieval query time")
    passthrough(bench_sub, "retrieval", "benchmarks.retrieval_accuracy", "retrieval accuracy per backend")
    passthrough(bench_sub, "soak", "benchmarks.soak", "hundreds of episodes: worker memory and descriptors")

    mem = sub.add_parser("memory", help="egocentric view memories")
    mem_sub = mem.add_subparsers(dest="memory_command", required=True)
    mb = mem_sub.add_parser("build", help="tour a kitchen and store its views")
    mb.add_argument("--task", type=_task_name, default=None)
    mb.add_argument("--layout", type=_choice_int(sorted(LAYOUTS), "layout"), required=True)
    mb.add_argument("--style", type=_choice_int(sorted(STYLES), "style"), default=0)
    mb.add_argument("--seed", type=int, default=0)
    mb.add_argument("--spacing", type=float, default=0.5, help="tour grid spacing in metres")
    mb.add_argument("--headings", type=int, default=8)
    mb.add_argument("--arm", choices=("stowed", "home"), default="stowed",
                    help="the arm's posture on the tour (stowed: out of every view)")
    mb.add_argument("--antialias", action="store_true",
                    help="multisample the colour frames as episodes do (slower; default off)")
    mb.add_argument("--out", required=True)
    mb.set_defaults(func=_cmd_memory_build)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ovmm`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if tuple(argv[:2]) in PASSTHROUGH:
        return _run_passthrough(PASSTHROUGH[tuple(argv[:2])], argv[2:])
    args = build_parser().parse_args(argv)
    if args.verbose:
        import ovmm

        ovmm.verbose()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from ovmm.records import OutputError, RunDirError
    from ovmm.scenario import ScenarioError

    try:
        return args.func(args)
    except (RunDirError, ScenarioError, FileNotFoundError, ValueError) as exc:
        # Bad input (a file, a field, a damaged run): say what and where, not a traceback.
        print(f"ovmm {args.command}: {exc}", file=sys.stderr)
        return 2
    except OutputError as exc:  # disk full or read-only output: finished episodes are kept
        print(f"ovmm {args.command}: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
