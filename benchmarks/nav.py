"""Navigation benchmark: base planning time, path optimality on open floor and path following.

Run: ``python benchmarks/nav.py [--layouts 0 1 2 3 4] [--queries N] [--paths N] [--seed N]``.
Prints one table. Planning queries are random collision-free start/goal pairs plus oracle-pose
goals (every task's targets) from random starts, on each layout's occupancy map; the open-floor
ratio is planned length over the straight-line distance; the follower drives planned paths from
random starts to oracle poses in the simulator.
Targets: planning < 50 ms median, open-floor ratio within 1.05, follower final error within
2 cm and 2 deg, a learned-retriever query <= 20 ms on one thread over a 500-view memory
(:func:`retrieval_rows`; ``--retrieval-only`` runs just those), and view-memory building against
the raw renderer (:func:`memory_rows`; ``--memory-only``).
"""

from __future__ import annotations  # noqa: I001  (ovmm sets MUJOCO_GL before mujoco loads)

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

# Run as a script, this folder is first on sys.path and this file would shadow the nav package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402

from ovmm.bootstrap import prepare_process  # noqa: E402

prepare_process()  # the rendering backend, then the text stack, before anything renders
from nav.follower import FollowStatus, make_follower  # noqa: E402
from nav.planner import PlanStatus, make_planner  # noqa: E402
from nav.settings import OmplPlannerSettings, PoseTrackingFollowerSettings, TeleportFollowerSettings  # noqa: E402
from ovmm.world.env import ROBOT_FOOTPRINT, make_env  # noqa: E402
from ovmm.world.geometry import BasePose  # noqa: E402
from ovmm.world.kitchen import build_kitchen  # noqa: E402
from ovmm.world.occupancy import OccupancyMap  # noqa: E402
from ovmm.world.tasks import TASKS, get_task  # noqa: E402

#: A table row: metric, measured value, target, whether the target is met (None: no target).
Row = tuple[str, str, str, bool | None]

PLANNING_TARGET_S = 0.050
OPEN_FLOOR_RATIO_TARGET = 1.05
OPEN_FLOOR_BOUNDS_M = (0.0, 6.0, 0.0, 6.0)


def _random_free_pose(planner, bounds_m, rng: np.random.Generator) -> BasePose:
    x_min, x_max, y_min, y_max = bounds_m
    while True:
        pose = BasePose(*rng.uniform([x_min, y_min, -math.pi], [x_max, y_max, math.pi]))
        if planner.is_valid(pose):
            return pose


def _oracle_goals(kitchen) -> list[BasePose]:
    """Every task's oracle pose for every target it has in this kitchen (duplicates dropped)."""
    goals = []
    for name in sorted(TASKS):
        try:
            task = get_task(name, kitchen)
        except ValueError:  # the layout lacks this task's fixture type
            continue
        goals.extend(task.oracle_pose(f) for f in task.candidates())
    return list(dict.fromkeys(goals))


def planning_rows(layouts, queries: int, rng: np.random.Generator) -> list[Row]:
    times_s, searched_s, statuses = [], [], []
    blocked_oracles = 0
    for layout in layouts:
        kitchen = build_kitchen(layout, 0)
        planner = make_planner(OmplPlannerSettings(), kitchen.occupancy, ROBOT_FOOTPRINT)
        pairs = [(_random_free_pose(planner, kitchen.bounds_m, rng),
                  _random_free_pose(planner, kitchen.bounds_m, rng)) for _ in range(queries)]
        for goal in _oracle_goals(kitchen):
            if not planner.is_valid(goal):
                blocked_oracles += 1
                continue
            pairs.append((_random_free_pose(planner, kitchen.bounds_m, rng), goal))
        for start, goal in pairs:
            result = planner.plan(start, goal)
            times_s.append(result.planning_time_s)
            if result.reason != "straight segment is free":
                searched_s.append(result.planning_time_s)
            statuses.append(result.status)
    median_s = statistics.median(times_s)
    p90_s = float(np.quantile(times_s, 0.9))
    exact = sum(s is PlanStatus.EXACT for s in statuses)
    return [
        (f"planning time, median of {len(times_s)} queries (layouts {list(layouts)})",
         f"{median_s * 1e3:.2f} ms", f"< {PLANNING_TARGET_S * 1e3:.0f} ms", median_s < PLANNING_TARGET_S),
        ("planning time, 90th percentile", f"{p90_s * 1e3:.2f} ms", "", None),
        (f"planning time, median of the {len(searched_s)} queries that needed a search",
         f"{statistics.median(searched_s) * 1e3:.2f} ms" if searched_s else "-", "", None),
        ("planning queries solved exactly", f"{exact}/{len(statuses)}", "", None),
        ("oracle goals the planner rejects (too close to a fixture)", f"{blocked_oracles}", "", None),
    ]


def open_floor_rows(queries: int, rng: np.random.Generator) -> list[Row]:
    occupancy = OccupancyMap.from_boxes(OPEN_FLOOR_BOUNDS_M, [])
    planner = make_planner(OmplPlannerSettings(), occupancy, ROBOT_FOOTPRINT)
    ratios = []
    for _ in range(queries):
        start = _random_free_pose(planner, OPEN_FLOOR_BOUNDS_M, rng)
        goal = _random_free_pose(planner, OPEN_FLOOR_BOUNDS_M, rng)
        result = planner.plan(start, goal)
        ratios.append(result.length_m / math.hypot(goal.x_m - start.x_m, goal.y_m - start.y_m))
    worst = max(ratios)
    return [(f"open-floor path length / straight line, worst of {len(ratios)}", f"{worst:.4f}",
             f"<= {OPEN_FLOOR_RATIO_TARGET}", worst <= OPEN_FLOOR_RATIO_TARGET)]


def follower_rows(layouts, paths_per_layout: int, rng: np.random.Generator) -> list[Row]:
    config = PoseTrackingFollowerSettings()
    follower = make_follower(config)
    teleport = make_follower(TeleportFollowerSettings())
    results, wall_s, goal_touches = [], 0.0, []
    for layout in layouts:
        env = make_env(layout, 0)
        planner = make_planner(OmplPlannerSettings(), env.kitchen.occupancy, ROBOT_FOOTPRINT)
        goals = [g for g in _oracle_goals(env.kitchen) if planner.is_valid(g)]
        for k in rng.choice(len(goals), size=min(paths_per_layout, len(goals)), replace=False):
            env.reset()
            # The arm stands out ahead of the planner's footprint: skip starts where it touches.
            while True:
                start = _random_free_pose(planner, env.kitchen.bounds_m, rng)
                env.set_base_pose(start)
                if not env.robot_kitchen_contacts():
                    break
            plan = planner.plan(start, goals[k])
            if plan.status is not PlanStatus.EXACT:
                continue
            t0_s = time.perf_counter()
            results.append(follower.follow(env, plan.path))
            wall_s += time.perf_counter() - t0_s
            # Whether the goal pose itself touches the kitchen (the arm stands out in front of
            # the base), which no follower can avoid.
            goal_touches.append(bool(teleport.follow(env, plan.path).contacts))
        env.close()
    reached = sum(r.status is FollowStatus.REACHED for r in results)
    worst_cm = max(r.position_error_m for r in results) * 100
    worst_deg = math.degrees(max(r.heading_error_rad for r in results))
    driven_m = sum(r.path_length_m for r in results)
    sim_s = sum(r.sim_time_s for r in results)
    tol_cm, tol_deg = config.tolerance_m * 100, math.degrees(config.tolerance_rad)
    return [
        (f"follower paths reached ({driven_m:.1f} m driven)", f"{reached}/{len(results)}",
         f"{len(results)}/{len(results)}", reached == len(results)),
        ("follower final position error, worst", f"{worst_cm:.2f} cm", f"<= {tol_cm:.0f} cm",
         worst_cm <= tol_cm),
        ("follower final heading error, worst", f"{worst_deg:.2f} deg", f"<= {tol_deg:.0f} deg",
         worst_deg <= tol_deg),
        ("follower simulated time per metre", f"{sim_s / driven_m:.2f} s/m", "", None),
        ("follower wall time per metre", f"{wall_s / driven_m:.2f} s/m", "", None),
        ("follower paths with kitchen contact; goal poses that touch when teleported to",
         f"{sum(r.contact_steps > 0 for r in results)}; {sum(goal_touches)}", "only those",
         all(r.contact_steps == 0 or touch for r, touch in zip(results, goal_touches, strict=True))),
        ("follower grip drift in the base frame, worst",
         f"{max(r.grip_drift_m for r in results) * 100:.2f} cm", "", None),
    ]


QUERY_TARGET_S = 0.020


def _bench_memory(n_views: int):
    """A memory of ``n_views`` real views: layout 1 toured at 0.45 m (disk-cached), cut to size."""
    from dataclasses import replace

    from nav.memory import ViewMemory, build_memory
    from ovmm.stages import cache_dir

    folder = cache_dir() / "bench" / "l1_s0_turn_on_microwave_0.45m_8h"
    try:
        memory = ViewMemory.load(folder)
    except (FileNotFoundError, ValueError):
        memory = build_memory(1, 0, task="turn_on_microwave", spacing_m=0.45, progress=False)
        memory.save(folder)
    if len(memory) < n_views:
        raise ValueError(f"{folder}: {len(memory)} views, fewer than the {n_views} asked for")
    cut = {k: getattr(memory, k)[:n_views] for k in ("poses", "T_world_camera", "rgb", "depth_m",
                                                     "segmentation")}
    return replace(memory, embeddings={}, **cut)


def retrieval_rows(n_views: int = 500, repeats: int = 30, backends: tuple[str, ...] = ("learned", "semantic")
                   ) -> list[Row]:
    """Query time per backend on one thread over an ``n_views`` memory (index built beforehand).

    A query is timed from the instruction string to the ranked views, text encoding included
    (the encoder's cache is cleared first); the learned backend's index (view embeddings, made
    once when a memory is built) is timed separately, per view.
    """
    import torch

    from nav.retrieval import make_retriever
    from ovmm.world.tasks import TASKS

    torch.set_num_threads(1)
    memory = _bench_memory(n_views)
    texts = sorted({t.format(burner="front left", side="left", side_phrase="on the left")
                    for cls in TASKS.values() for t in cls.heldout_instructions})
    rows: list[Row] = []
    for name in backends:
        retriever = make_retriever(name)
        t0 = time.perf_counter()
        retriever.prepare_memory(memory)
        retriever.retrieve(memory, texts[0])  # builds any index a backend keeps
        index_s = time.perf_counter() - t0
        times = []
        for i in range(repeats):
            retriever.encoder._cache.clear()  # the text encoding is part of a query
            t0 = time.perf_counter()
            retriever.retrieve(memory, texts[i % len(texts)])
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        rows.append((f"retrieval query, {name}, {n_views} views, 1 thread (median)", f"{1e3 * med:.1f} ms",
                     f"<= {1e3 * QUERY_TARGET_S:.0f} ms" if name == "learned" else "",
                     med <= QUERY_TARGET_S if name == "learned" else None))
        rows.append((f"retrieval index, {name} (once per memory)",
                     f"{1e3 * index_s / n_views:.1f} ms/view", "", None))
    return rows


def _legacy_frame(env) -> None:
    """An ego frame as it was rendered before session 8: three GL passes, nothing culled."""
    from benchmarks.world import three_pass_frame

    three_pass_frame(env._ego.renderer, env.mj_data, env._ego.camera_id, env._ego.option)


def memory_rows(layout: int = 5, spacing_m: float = 1.0, raw_frames: int = 40,
                repeats: int = 2) -> list[Row]:
    """View-memory building against the raw renderer, in views per second, in this process.

    ``build_memory`` of one kitchen (the disambiguation scene of ``layout``, a coarse tour so it
    stays short): the default tour (arm stowed, colour frames not multisampled), the same tour
    multisampled as episodes render, and the arm at home (as tours were before session 9),
    against ``raw_frames`` bare ``render_ego`` calls (arm at home) in the same environment, and
    against the same frames rendered as before session 8 (three passes, no culling): the raw
    renderer the issue's 5x is measured against. Each build is timed ``repeats`` times (the
    fastest counts); the renderers' one-time set-up is timed apart, and so is saving the default
    memory (PNG and compressed arrays), which a run pays once per memory.
    """
    import tempfile

    from nav.memory import build_memory
    from ovmm.world.env import make_env

    tours = {"stowed, not multisampled (the default)": {"arm": "stowed", "antialias": False},
             "stowed, multisampled": {"arm": "stowed", "antialias": True},
             "at home, multisampled (before session 9)": {"arm": "home", "antialias": True}}
    env = make_env(layout, 0)
    try:
        # One-time costs out of the way first (a run pays them once per worker and kitchen): the
        # GL contexts of both renderers and the robot meshes' convex hulls.
        env.reset()
        t0 = time.perf_counter()
        env.render_ego()
        env.render_ego(antialias=False)
        setup_s = time.perf_counter() - t0
        build_s, memories = {}, {}
        for name, kwargs in tours.items():
            times = []
            for _ in range(repeats):  # the fastest of a few: these machines are noisy
                t0 = time.perf_counter()
                memories[name] = build_memory(layout, 0, task="close_drawer_disambig", spacing_m=spacing_m,
                                              progress=False, env=env, **kwargs)
                times.append(time.perf_counter() - t0)
            build_s[name] = min(times)
        memory = next(iter(memories.values()))
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            memory.save(tmp)
            save_s = time.perf_counter() - t0
        raw, legacy, legacy_view = [], [], []
        for pose in [memory.pose(i) for i in range(min(raw_frames, len(memory)))]:
            t0 = time.perf_counter()
            env.set_base_pose(pose)  # a tour step as before session 8: move, then three passes
            _legacy_frame(env)
            legacy_view.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            env.render_ego()
            raw.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            _legacy_frame(env)
            legacy.append(time.perf_counter() - t0)
    finally:
        env.close()
    raw_s, legacy_s = statistics.median(raw), statistics.median(legacy)
    before_s = statistics.mean(legacy_view)
    per_view = {name: s / len(memory) for name, s in build_s.items()}
    default = next(iter(tours))
    speedup = before_s / per_view[default]
    with_save = before_s / ((build_s[default] + save_s) / len(memory))
    return [
        *[(f"view memory build, layout {layout}, {len(memory)} views, arm {name}",
           f"{1 / per_view[name]:.1f} views/s ({1e3 * per_view[name]:.0f} ms/view)", "", None)
          for name in tours],
        ("one-time set-up: both renderers' GL contexts and mesh hulls", f"{setup_s:.2f} s", "", None),
        (f"saving that memory ({len(memory)} views)", f"{1e3 * save_s / len(memory):.1f} ms/view", "", None),
        ("raw ego frame, arm at home (RGB, depth, segmentation; median)", f"{1e3 * raw_s:.0f} ms", "", None),
        ("ego frame as before session 8 (three passes, unculled, arm at home)", f"{1e3 * legacy_s:.0f} ms",
         "", None),
        ("ego frame speed-up over before (same views, same run)", f"{legacy_s / raw_s:.2f}x", "", None),
        ("a tour step as before session 8 (move the base, three passes, unculled, arm home)",
         f"{1 / before_s:.1f} views/s ({1e3 * before_s:.0f} ms/view)", "", None),
        ("memory build (the default tour) over the tour as before (views/s)", f"{speedup:.2f}x", ">= 5x",
         speedup >= 5.0),
        ("... with saving the memory", f"{with_save:.2f}x", "", None),
    ]


def _print_table(rows: list[Row]) -> None:
    header = ("metric", "value", "target", "ok")
    cells = [header] + [(m, v, t, "" if ok is None else ("yes" if ok else "NO")) for m, v, t, ok in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(4)]
    for i, row in enumerate(cells):
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--layouts", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--queries", type=int, default=40, help="random planning queries per layout")
    p.add_argument("--paths", type=int, default=3, help="followed paths per layout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--retrieval-only", action="store_true", help="only the retrieval rows")
    p.add_argument("--views", type=int, default=500, help="views in the retrieval memory")
    p.add_argument("--memory-only", action="store_true", help="only the memory-building rows")
    args = p.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    rows: list[Row] = []
    if args.memory_only:
        _print_table(memory_rows())
        return
    if not args.retrieval_only:
        rows += planning_rows(args.layouts, args.queries, rng)
        rows += open_floor_rows(args.queries, rng)
        rows += follower_rows(args.layouts, args.paths, rng)
        rows += memory_rows()
    rows += retrieval_rows(args.views)
    _print_table(rows)


if __name__ == "__main__":
    main()
