"""The ``ovmm`` command line: one ``main(argv)`` with a sub-command per job."""

from __future__ import annotations

import argparse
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
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ovmm`` console script."""
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
