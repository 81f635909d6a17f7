"""Placer decision-time benchmark: milliseconds per decision for every placer, batch 1, one thread.

Run: ``python benchmarks/placers.py [--artifacts artifacts/moflo] [--repeats 30]``.
Prints one table. Each decision is the placer's full ``place`` call on a real ego frame (layout
0, close_drawer, from the 1.5 m start view): for the learned placers that is back-projection,
the fixed-size point subset, Point-BERT, the text encoder and the head. The text encoder caches
per instruction string: the ``cold`` columns clear that cache before every call (the encoding is
timed), the ``cached text`` column keeps it (a repeated instruction; reported separately, never
as the decision time). Learned placers without a shipped checkpoint are listed as skipped.
Target: MoFlo <= 25 ms median, cold.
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

import ovmm  # noqa: E402, F401  (MUJOCO_GL before mujoco)
from moflo.config import get_config  # noqa: E402
from moflo.placer import PLACERS, LearnedPlacer, PlacementContext, endpoint_placers, make_placer  # noqa: E402
from moflo.text import make_text_encoder  # noqa: E402
from ovmm.world.kitchen import facing_pose  # noqa: E402

MOFLO_TARGET_MS = 25.0
N2M_TASKS = (
    "turn_on_microwave",
    "close_drawer",
    "close_single_door",
    "turn_on_sink_faucet",
    "turn_on_stove",
    "close_drawer_disambig",
)


def checkpoint_settings(artifacts: Path) -> dict[str, object]:
    """Placer name -> its ``checkpoint`` setting from the shipped artifacts (missing ones absent)."""
    out: dict[str, object] = {}
    for name, file in (
        ("moflo", "main.pt"),
        ("moflo[disambig]", "disambig.pt"),
        ("regression", "regression.pt"),
        ("velocity_flow", "velocity_flow.pt"),
        ("score_only", "score_only.pt"),
    ):
        if (artifacts / file).is_file():
            out[name] = artifacts / file
    n2m = {t: artifacts / f"n2m_{t}.pt" for t in N2M_TASKS if (artifacts / f"n2m_{t}.pt").is_file()}
    if n2m:
        out["n2m"] = n2m
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--artifacts", default="artifacts/moflo")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--config", default="cpu_small")
    p.add_argument("--fp32", action="store_true",
                   help="float32 matmuls even where the CPU has native bf16 (the path of a CPU without it)")
    p.add_argument("--point-subsets", type=int, nargs="+", default=[1],
                   help="also time the endpoint placers with K point subsets per decision")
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
    start = facing_pose(task.target_fixture(inst), env.kitchen, 1.5)
    env.set_base_pose(start)
    frame = env.render_ego()
    env.close()
    context = PlacementContext(
        kitchen=env.kitchen,
        task_name=inst.task,
        target_fixture=inst.target,
        target_role=inst.target_role,
        footprint=ROBOT_FOOTPRINT,
    )
    ckpts = checkpoint_settings(Path(args.artifacts))
    names = [n for n in PLACERS if not issubclass(PLACERS[n], LearnedPlacer)]
    names += sorted(n for n in ckpts)
    endpoint = set(endpoint_placers())
    for k in args.point_subsets:
        if k > 1:
            names += [f"{n}@{k}" for n in sorted(ckpts) if n.split("[")[0] in endpoint]
    skipped = sorted(n for n in PLACERS if issubclass(PLACERS[n], LearnedPlacer) and n not in ckpts)
    rows = []
    for name in names:
        base, _, subsets = name.partition("@")
        kind = base.split("[")[0]
        settings = {"checkpoint": ckpts[base], "text_encoder": text_encoder} if base in ckpts else {}
        if subsets:
            settings["point_subsets"] = int(subsets)
        placer = make_placer(kind, **settings)
        times, cached, stages = [], [], {}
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
        f"(layout 0, {inst.task}, start view 1.5 m); {path}; NAME@K = K point subsets per decision"
    )
    print(f"{'placer':<18}{'cold median ms':>15}{'cold p90 ms':>12}{'cached text ms':>15}  "
          "cold stages (median ms)")
    for name, median, p90, cached_ms, med in rows:
        stage = ", ".join(f"{k} {v:.1f}" for k, v in med.items())
        flag = ""
        if name == "moflo":
            flag = (
                f"  [target <= {MOFLO_TARGET_MS:.0f} ms: {'met' if median <= MOFLO_TARGET_MS else 'MISSED'}]"
            )
        print(f"{name:<18}{median:>15.1f}{p90:>12.1f}{cached_ms:>15.1f}  {stage}{flag}")
    if skipped:
        print(f"skipped (no shipped checkpoint): {', '.join(skipped)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
