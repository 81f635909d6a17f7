"""Retrieval-navigator accuracy: is the target visible from the returned pose?

For every task and layout a view memory is built with the task's fixture states applied (seed 0;
``--seeds 0 1 2`` builds one per seed, other drawers or openings, three times the scenes a cell holds),
toured as the navigator tours by default (its ``memory_spacing_m`` and ``memory_headings``: 0.5 m,
8 headings; ``--spacing 1.0`` gives the sparser memories of the figures before session 17), then
every paraphrase of the pool is queried (for the drawer disambiguation tasks, for every side)
and the returned pose is re-rendered in that state, with the arm as on the memory's tour
(``--arm``, stowed by default); success is ``is_visible(target, frame)``. For the drawer
disambiguation tasks a second, stricter figure is printed beside it (``largest``): the named
drawer must also cover more of the image than each other candidate; and a third (``largest,
arm home``): the same from the frame with the arm at home, as the robot sees the drawers when
the policy is about to start (the gripper then hides part of the image's lower middle). Beside
them, ``[largest, attainable]``: whether the memory holds any view at all in which the named
drawer is the largest (read from its segmentation), the ceiling of the ``largest`` figure.

Columns (style 0): train layouts (0-4) with train paraphrases, train layouts with held-out
paraphrases, held-out layouts (5-9) with held-out paraphrases; then, for every other style
given in ``--styles``, held-out layouts with held-out paraphrases in that style. With
``--heldout-layouts-train-para`` a last column gives held-out layouts with the training
paraphrases in style 0: what the shipped scenarios ask (``instruction_pool: train``).

    python benchmarks/retrieval_accuracy.py --backends learned semantic --styles 0 3 4 --jobs 2 \
        --memory-dir /tmp/ovmm_memories
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from multiprocessing import get_context
from pathlib import Path

# Run as a script, benchmarks/ comes first on sys.path and its nav.py would shadow the nav package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402

from ovmm.bootstrap import prepare_process  # noqa: E402

prepare_process()  # the rendering backend, then the text stack, before anything renders
from nav.settings import MemoryNavigatorSettings  # noqa: E402
from ovmm.world.camera import MIN_VISIBLE_PIXEL_SHARE  # noqa: E402
from ovmm.world.layouts import HELDOUT_LAYOUTS, TRAIN_LAYOUTS  # noqa: E402
from ovmm.world.tasks import TASKS  # noqa: E402

COLUMNS = (("train layouts / train para", TRAIN_LAYOUTS, "train", 0),
           ("train layouts / held-out para", TRAIN_LAYOUTS, "heldout", 0),
           ("held-out layouts / held-out para", HELDOUT_LAYOUTS, "heldout", 0))
DISAMBIG = ("close_drawer_disambig", "close_drawer_disambig_three")
#: The navigator's memory settings: the benchmark tours as an episode does unless told otherwise.
NAV_DEFAULTS = MemoryNavigatorSettings()


def queries(task, pool: str, targets: list[str], max_draws: int = 400):
    """Every paraphrase of ``pool`` for each target, as task instances (drawn, not hand-built)."""
    out = []
    n_templates = len(task.instructions(pool))
    for target in targets:
        seen = {}
        for s in range(max_draws):
            inst = task.sample(np.random.default_rng(s), pool, target=target)
            seen.setdefault(inst.paraphrase_index, inst)
            if len(seen) == n_templates:
                break
        out.extend(seen[k] for k in sorted(seen))
    return out


def memory_for(layout: int, style: int, task_name: str, args, env, seed: int = 0):
    from nav.memory import ViewMemory, build_memory, tour_tag

    path = None
    if args.memory_dir:
        name = (f"l{layout}_s{style}_{task_name}_sp{args.spacing}_h{args.headings}_"
                f"{tour_tag(args.arm, args.antialias)}" + (f"_seed{seed}" if seed else ""))
        path = Path(args.memory_dir) / name
        if (path / "meta.json").is_file():
            memory = ViewMemory.load(path)
            # Put the env into the same fixture states the memory was toured in.
            env.reset()
            task = TASKS[task_name](env.kitchen)
            task.apply(env, task.sample(np.random.default_rng(seed)))
            return memory
    memory = build_memory(layout, style, task=task_name, seed=seed, spacing_m=args.spacing,
                          n_headings=args.headings, progress=False, env=env, arm=args.arm,
                          antialias=args.antialias)
    if path is not None:
        memory.save(path)
    return memory


def _attainable(memory, target: str, targets: list[str]) -> bool:
    """Some view of the memory shows ``target`` visible and at least as large as every other candidate."""
    from nav.retriever_data import fixture_pixel_counts

    names = list(memory.fixture_names)
    seg = memory.segmentation
    counts = fixture_pixel_counts(seg, len(names)) / (seg.shape[1] * seg.shape[2])
    share = counts[:, names.index(target)]
    ok = share >= MIN_VISIBLE_PIXEL_SHARE
    for other in targets:
        if other != target:
            ok &= share >= counts[:, names.index(other)]
    return bool(ok.any())


def _largest(frame, target: str, targets: list[str]) -> bool:
    """The target is visible and covers at least as much of the frame as every other candidate."""
    share = frame.pixel_share(target)
    others = (frame.pixel_share(t) for t in targets if t != target)
    return share >= MIN_VISIBLE_PIXEL_SHARE and all(share >= o for o in others)


#: Per process: the last kitchen's environment and the retrievers (jobs come ordered by kitchen,
#: and building an environment or loading a model costs more than a job's queries).
_ENV: dict[tuple[int, int], object] = {}
_RETRIEVERS: dict[str, object] = {}


def _env_for(layout: int, style: int):
    from ovmm.world.env import make_env

    if (layout, style) not in _ENV:
        for old in _ENV.values():
            old.close()
        _ENV.clear()
        _ENV[(layout, style)] = make_env(layout, style)
    return _ENV[(layout, style)]


def run_job(job):
    """Build (or load) one memory and run its queries; returns result rows and timings."""
    layout, style, task_name, pools, args, seed = job
    from nav.retrieval import make_retriever, parse_instruction

    env = _env_for(layout, style)
    t0 = time.perf_counter()
    memory = memory_for(layout, style, task_name, args, env, seed)
    build_s = time.perf_counter() - t0
    task = TASKS[task_name](env.kitchen)
    if task_name in DISAMBIG:
        targets = [f.name for f in task.candidates()]
    else:
        targets = [memory.task_instance["target"]]
    side_of = {f.name: s for s, f in task.named().items()} if task_name in DISAMBIG else {}
    attainable = {t: _attainable(memory, t, targets) for t in targets} if task_name in DISAMBIG else {}
    rows, index_s = [], {}
    for backend in args.backends:
        if backend not in _RETRIEVERS:
            _RETRIEVERS[backend] = make_retriever(backend, **({"weights_path": args.weights_path}
                                                              if backend in ("clip", "learned") else {}))
        retriever = _RETRIEVERS[backend]
        t0 = time.perf_counter()
        # Scoring any instruction once builds the memory's index, so queries are timed alone.
        retriever.prepare_memory(memory)
        retriever.score_views(memory, parse_instruction("close the drawer"))
        index_s[backend] = time.perf_counter() - t0
        for pool in pools:
            for inst in queries(task, pool, targets):
                t0 = time.perf_counter()
                result = retriever.retrieve(memory, inst.full_instruction)
                query_s = time.perf_counter() - t0
                posture = "stowed" if memory.arm == "stowed" else "current"
                (frame,), at_home = env.render_ego_at([result.pose], arm=posture), None
                if task_name in DISAMBIG:
                    (at_home,) = env.render_ego_at([result.pose])
                share = frame.pixel_share(inst.target)
                ok = share >= MIN_VISIBLE_PIXEL_SHARE
                largest = _largest(frame, inst.target, targets)
                largest_home = at_home is not None and _largest(at_home, inst.target, targets)
                if args.failures_dir and not largest:
                    import cv2

                    out = Path(args.failures_dir)
                    out.mkdir(parents=True, exist_ok=True)
                    slug = "".join(c if c.isalnum() else "_" for c in inst.full_instruction)[:60]
                    cv2.imwrite(str(out / f"{backend}_l{layout}_s{style}_seed{seed}_{task_name}_{slug}.png"),
                                memory.rgb[result.view_index][..., ::-1])
                rows.append({"backend": backend, "task": task_name, "layout": layout, "style": style,
                             "seed": seed,
                             "pool": pool, "side": side_of.get(inst.target), "ok": ok,
                             "largest": largest, "largest_home": largest_home,
                             "attainable": attainable.get(inst.target, True), "query_s": query_s,
                             "instruction": inst.full_instruction, "view_index": result.view_index})
    return rows, {"layout": layout, "task": task_name, "seed": seed, "views": len(memory), "build_s": build_s,
                  "index_s": index_s}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", nargs="+", default=["learned", "semantic"],
                    help="retrieval backends, each queried on the same memories")
    ap.add_argument("--weights-path", default=None,
                    help="CLIP checkpoint for the clip backend; retriever weights for the learned one "
                         "(default: the shipped ones)")
    ap.add_argument("--spacing", type=float, default=NAV_DEFAULTS.memory_spacing_m,
                    help="tour grid spacing, m (default: the navigator's, as runs build memories; "
                         "sessions 7-16 measured at 1.0)")
    ap.add_argument("--arm", choices=("stowed", "home"), default="stowed",
                    help="the arm's posture on the memories' tours (the harness's default: stowed)")
    ap.add_argument("--headings", type=int, default=NAV_DEFAULTS.memory_headings)
    ap.add_argument("--antialias", action="store_true",
                    help="multisampled tours (as before session 11); default: as runs tour")
    ap.add_argument("--styles", type=int, nargs="+", default=[0],
                    help="style 0 gives the three main columns; every other style adds a held-out column")
    ap.add_argument("--layouts", type=int, nargs="*", default=list(TRAIN_LAYOUTS + HELDOUT_LAYOUTS))
    ap.add_argument("--tasks", nargs="*", default=sorted(TASKS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="task-instance seeds: one memory per seed, its fixture states drawn from it (which "
                         "drawer or door is open, how far); seed 0 alone gave the figures until session 20")
    ap.add_argument("--heldout-layouts-train-para", action="store_true",
                    help="also query the training paraphrases on the held-out layouts (style 0), as the "
                         "shipped scenarios do (instruction_pool: train)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--memory-dir", default=None, help="cache memories here (built once, reused)")
    ap.add_argument("--show-failures", action="store_true",
                    help="print every query whose view misses the target (and, for the drawer "
                         "disambiguation tasks, every one where the named drawer is not the largest)")
    ap.add_argument("--failures-dir", default=None,
                    help="write the retrieved view of every failed query here as a PNG")
    args = ap.parse_args(argv)

    jobs = []
    for style in args.styles:
        for layout in args.layouts:
            if style != 0 and layout not in HELDOUT_LAYOUTS:
                continue
            pools = ("train", "heldout") if layout in TRAIN_LAYOUTS or (
                style == 0 and args.heldout_layouts_train_para) else ("heldout",)
            jobs.extend((layout, style, t, pools, args, seed) for seed in args.seeds for t in args.tasks)
    columns = COLUMNS + tuple((f"style {st}, held-out layouts / para", HELDOUT_LAYOUTS, "heldout", st)
                              for st in args.styles if st != 0)
    if args.heldout_layouts_train_para:
        columns += (("held-out layouts / train para (as scenarios ask)", HELDOUT_LAYOUTS, "train", 0),)
    t_start = time.perf_counter()
    if args.jobs > 1:
        with get_context("spawn").Pool(args.jobs) as pool:
            # One kitchen a worker: its jobs come together.
            outputs = pool.map(run_job, jobs, chunksize=len(args.tasks) * len(args.seeds))
    else:
        outputs = [run_job(j) for j in jobs]
    rows = [r for rs, _ in outputs for r in rs]
    stats = [s for _, s in outputs]

    def cell(sel, key="ok"):
        if not sel:
            return "-"
        return f"{100 * np.mean([r[key] for r in sel]):5.1f}% ({sum(r[key] for r in sel)}/{len(sel)})"

    summary = {}
    for backend in args.backends:
        mine = [r for r in rows if r["backend"] == backend]
        grouped = defaultdict(list)
        for r in mine:
            for name, layouts, pool, style in columns:
                if r["layout"] in layouts and r["pool"] == pool and r["style"] == style:
                    keys = {(r["task"], None), (r["task"], r["side"]), ("ALL", None)}
                    for task, side in keys:
                        grouped[(task, side, name)].append(r)
        width = 30
        header = f"{'task':{width}s}" + "".join(f" | {name:>32s}" for name, *_ in columns)
        print(f"\nretrieval accuracy, backend {backend}, spacing {args.spacing} m, "
              f"{args.headings} headings, styles {args.styles}")
        print(header)
        print("-" * len(header))
        for task in [*args.tasks, "ALL"]:
            sides = ("left", "middle", "right") if task in DISAMBIG else ()
            for side in (None, *sides):
                keys = ("ok", "largest", "largest_home", "attainable") if task in DISAMBIG else ("ok",)
                for key in keys:
                    label = (task if side is None else f"  {side}") + \
                        {"ok": "", "largest": " [largest]", "largest_home": " [largest, arm home]",
                         "attainable": " [largest, attainable]"}[key]
                    cells = [cell(grouped.get((task, side, name), []), key) for name, *_ in columns]
                    if side and all(c == "-" for c in cells):
                        continue
                    print(f"{label:{width}s}" + "".join(f" | {c:>32s}" for c in cells))
                    summary[(backend, task, label)] = cells
        q = np.array([r["query_s"] for r in mine])
        print(f"\nqueries: {len(mine)}; retrieval time per query: mean {1e3 * q.mean():.1f} ms, "
              f"p95 {1e3 * np.percentile(q, 95):.1f} ms (memory index built beforehand; threads unpinned)")
    held = [i for i, (name, *_) in enumerate(columns) if "held-out layouts" in name]
    print("\nside by side, held-out layouts / held-out paraphrases (" +
          ", ".join(columns[i][0] for i in held) + ")")
    rows_seen = list(dict.fromkeys((task, label) for _, task, label in summary))
    print(f"{'task':38s}" + "".join(f" | {b:>24s}" for b in args.backends))
    for task, label in rows_seen:
        print(f"{label:38s}" + "".join(
            " | " + " / ".join(summary.get((b, task, label), ["-"] * len(columns))[i].split(" (")[0].strip()
                               for i in held).rjust(24) for b in args.backends))
    views = np.array([s["views"] for s in stats])
    index = {b: np.mean([s["index_s"][b] for s in stats]) for b in args.backends}
    print(f"memories: {len(stats)}; views per memory: mean {views.mean():.0f} "
          f"(min {views.min()}, max {views.max()}); build/load mean "
          f"{np.mean([s['build_s'] for s in stats]):.1f} s; index mean "
          + ", ".join(f"{b} {v:.2f} s" for b, v in index.items())
          + f"; total {time.perf_counter() - t_start:.0f} s")
    if args.show_failures:
        for r in rows:
            if not r["ok"] or (r["task"] in DISAMBIG and not r["largest"]):
                what = "FAIL" if not r["ok"] else "NOT LARGEST"
                seed = f" seed {r['seed']}" if r["seed"] else ""
                print(f"{what} {r['backend']} layout {r['layout']} style {r['style']}{seed} {r['task']} "
                      f"[{r['pool']}] {r['instruction']!r} -> view {r['view_index']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
