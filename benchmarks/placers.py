"""Placer decision-time benchmark: milliseconds per decision for every placer, batch 1, one thread.

Run: ``python benchmarks/placers.py [--repeats 30] [--fp32] [--point-subsets 1 8]``.
Prints one table, which matmul path ran (bfloat16 where the CPU has native bf16, else float32;
``--fp32`` forces float32, the path of a CPU without bf16) and whether the allocator keeps freed
buffers (:func:`ovmm.bootstrap.tune_allocator`; ``OVMM_TUNE_MALLOC=0`` for glibc's defaults).
Every registered placer is built from its default settings (:mod:`moflo.settings`, the shipped
checkpoint), with one point subset per decision; ``NAME@K`` rows time the endpoint placers with
K subsets (the scenario default is 8). Each decision is the placer's full ``place`` call on a
real ego frame (layout 0, close_drawer, from the 1.5 m start view): for the learned placers that
is back-projection, the fixed-size point subset, Point-BERT, the text encoder and the head. The
text encoder caches per instruction string: the ``cold`` columns clear that cache before every
call (the encoding is timed), the ``cached text`` column keeps it (a repeated instruction;
reported separately, never as the decision time). Learned placers without a shipped checkpoint
are listed as skipped.
Target: MoFlo <= 25 ms median, cold.

``mobipi`` (a search over rendered candidates, seconds per decision) runs ``--mobipi-repeats``
decisions (1 by default) at its default budget (2 500 + 500 renders; ``--mobipi-budget N M`` for
another), from the same frame in the same process, and the table ends with MoFlo's speed-up over
it: the ratio of their median decision times (target: at least 1000x on one core).
"""

from __future__ import annotations  # noqa: I001  (ovmm sets MUJOCO_GL before mujoco loads)

import argparse
import statistics
import sys
import time
from pathlib import Path

# Run as a script, this folder is first on sys.path; the repository root must be importable.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ovmm.bootstrap import prepare_process, tune_allocator  # noqa: E402

prepare_process()  # the rendering backend, then the text stack, before anything renders
from moflo.config import get_config  # noqa: E402
from moflo.placer import PlacementContext, make_placer  # noqa: E402
from moflo.settings import PLACER_SETTINGS, MoFloSettings, endpoint_types  # noqa: E402
from moflo.text import make_text_encoder  # noqa: E402

MOFLO_TARGET_MS = 25.0
SPEEDUP_TARGET = 1000.0
#: Placers that render the scene: timed over few decisions, no cached-text column.
SEARCH_PLACERS = ("mobipi",)


def placer_rows(task_name: str) -> dict[str, dict]:
    """Row name -> placer keyword arguments: every registered placer from its default settings
    (the shipped checkpoint for ``task_name``), plus MoFlo's disambiguation model."""
    rows = {name: cls().placer_kwargs(task_name) for name, cls in sorted(PLACER_SETTINGS.items())}
    rows["moflo[disambig]"] = MoFloSettings().placer_kwargs("close_drawer_disambig")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--config", default="cpu_small")
    p.add_argument("--fp32", action="store_true",
                   help="float32 matmuls even where the CPU has native bf16 (the path of a CPU without it)")
    p.add_argument("--point-subsets", type=int, nargs="+", default=[1],
                   help="also time the endpoint placers with K point subsets per decision")
    p.add_argument("--mobipi-repeats", type=int, default=1,
                   help="mobipi decisions timed (each takes minutes)")
    p.add_argument("--mobipi-budget", type=int, nargs=2, metavar=("INITIAL", "OPTIMISED"), default=None,
                   help="mobipi's candidate budget (default: its settings', 2500 500)")
    p.add_argument("--only", nargs="+", default=None, help="time only these rows (e.g. moflo mobipi)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import moflo.pointbert as pointbert

    native_bf16 = pointbert._bf16_default()
    if args.fp32:
        pointbert.INFERENCE_MATMUL_DTYPE = torch.float32
    path = ("bfloat16 matmuls (native bf16 on this CPU)" if pointbert.INFERENCE_MATMUL_DTYPE == torch.bfloat16
            else f"float32 matmuls (this CPU {'has' if native_bf16 else 'has no'} native bf16)")
    # The text encoder first: importing transformers after the renderer's GL context segfaults.
    text_encoder = make_text_encoder(get_config(args.config).text)
    from ovmm.world.env import ROBOT_FOOTPRINT, make_env
    from ovmm.world.tasks import get_task

    env = make_env(0, 0)
    env.reset()
    task = get_task("close_drawer", env.kitchen)
    inst = task.sample(np.random.default_rng(0), "train")
    task.apply(env, inst)
    start = task.start_view_pose(inst)
    env.set_base_pose(start)
    frame = env.render_ego()
    from ovmm.stages import scene_id
    from ovmm.world.views import SceneViews

    context = PlacementContext(
        kitchen=env.kitchen,
        task_name=inst.task,
        target_fixture=inst.target,
        target_role=inst.target_role,
        footprint=ROBOT_FOOTPRINT,
        occupancy=env.kitchen.occupancy_with_open(dict(inst.initial_joints)),
        views=SceneViews(env),  # for the placers that render the scene (mobipi); the state is restored
        scene_id=scene_id(task, inst),
    )
    rows_kwargs = placer_rows(inst.task)
    if args.mobipi_budget and "mobipi" in rows_kwargs:
        rows_kwargs["mobipi"].update(n_initial=args.mobipi_budget[0], n_optimised=args.mobipi_budget[1])
    if args.only:
        rows_kwargs = {k: v for k, v in rows_kwargs.items() if k in args.only}
    names, skipped = [], []
    for name, kwargs in rows_kwargs.items():
        (skipped if "checkpoint" in kwargs and not kwargs["checkpoint"] else names).append(name)
    endpoint = set(endpoint_types())
    for k in args.point_subsets:
        if k > 1:
            names += [f"{n}@{k}" for n in list(names) if n.split("[")[0] in endpoint and "@" not in n]
    rows = []
    for name in names:
        base, _, subsets = name.partition("@")
        kind = base.split("[")[0]
        settings = dict(rows_kwargs[base])
        if "checkpoint" in settings:
            settings["text_encoder"] = text_encoder
        if kind in endpoint:
            settings["point_subsets"] = int(subsets) if subsets else 1  # the paper's one subset unless @K
        placer = make_placer(kind, **settings)
        times, cached, stages = [], [], {}
        if kind in SEARCH_PLACERS:
            for _ in range(args.mobipi_repeats):
                t0 = time.perf_counter()
                placement = placer.place(frame, inst.instruction, start, context)
                times.append(1e3 * (time.perf_counter() - t0))
                for k, v in placement.timings_ms.items():
                    stages.setdefault(k, []).append(v)
            med = {k: statistics.median(v) for k, v in stages.items() if k != "total"}
            med["renders"] = placement.info["renders"]
            rows.append((name, statistics.median(times), max(times), float("nan"), med))
            continue
        for i in range(args.repeats + 3):
            text_encoder._cache.clear()  # time the text encoding, not a cache hit
            t0 = time.perf_counter()
            placement = placer.place(frame, inst.instruction, start, context)
            dt = 1e3 * (time.perf_counter() - t0)
            t1 = time.perf_counter()
            placer.place(frame, inst.instruction, start, context)  # same instruction: cache hit
            dt_cached = 1e3 * (time.perf_counter() - t1)
            if i >= 3:  # warm-up calls excluded
                times.append(dt)
                cached.append(dt_cached)
                for k, v in placement.timings_ms.items():
                    stages.setdefault(k, []).append(v)
        med = {k: statistics.median(v) for k, v in stages.items() if k != "total"}
        rows.append((name, statistics.median(times), float(np.percentile(times, 90)),
                     statistics.median(cached), med))
    print(
        f"placer decision time, batch 1, {torch.get_num_threads()} thread, {args.repeats} calls each "
        f"(layout 0, {inst.task}, start view 1.5 m); {path}; allocator "
        f"{'tuned (freed buffers reused)' if tune_allocator() else 'with its defaults'}; "
        "NAME@K = K point subsets per decision"
    )
    print(f"{'placer':<18}{'cold median ms':>15}{'cold p90 ms':>12}{'cached text ms':>15}  "
          "cold stages (median ms)")
    for name, median, p90, cached_ms, med in rows:
        stage = ", ".join(f"{k} {v:.1f}" for k, v in med.items())
        flag = ""
        if name.split("@")[0] == "moflo":  # one subset, and the scenario default of 8
            flag = (
                f"  [target <= {MOFLO_TARGET_MS:.0f} ms: {'met' if median <= MOFLO_TARGET_MS else 'MISSED'}]"
            )
        print(f"{name:<18}{median:>15.1f}{p90:>12.1f}{cached_ms:>15.1f}  {stage}{flag}")
    by_name = {r[0]: r[1] for r in rows}
    for name in (n for n in by_name if n.split("@")[0] == "moflo" and "mobipi" in by_name):
        ratio = by_name["mobipi"] / by_name[name]
        print(f"{name} speed-up over mobipi (median decision times, same run): {ratio:,.0f}x "
              f"[target >= {SPEEDUP_TARGET:,.0f}x: {'met' if ratio >= SPEEDUP_TARGET else 'MISSED'}]; "
              f"mobipi {by_name['mobipi'] / 1e3:.1f} s per decision")
    env.close()
    if skipped:
        print(f"skipped (no shipped checkpoint): {', '.join(skipped)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
