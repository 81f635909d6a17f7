"""Rendering placement corpora for MoFlo: (o, instruction, x0, x1, w) tuples in the kitchens.

A *scene* is one (task, layout, style, target) setup (for the disambiguation tasks one (task,
layout, style): every side's target lives in the same scene). For each scene we draw query poses
``x0``, apply the task's fixture start state for the target, teleport the base to ``x0``, render
the ego RGB-D frame once, back-project it to a base-frame cloud and keep a fixed-size subset
(:func:`~moflo.pointbert.prepare_points`, stored as float16 xyz + rgb; with ``--point-subsets K``
K independent draws, the first being the one-subset corpus's own). Every rendered
observation is paired with every training paraphrase of the task (for the stove: the templates
filled with that observation's burner), with ``x1`` the task's oracle pose for the target.

Query-pose distributions (all draws collision-free for the robot footprint on the static
occupancy map; see :class:`QueryDistribution`):

* five main tasks: 50 % around the oracle (uniform +-0.4 m off the counter, +-0.5 m along it,
  heading +-30 deg, in the oracle's frame), 50 % around the 1.5 m start-view pose in front of
  the target (uniform +-0.3 m box, +-25 deg); plus ``main_nav_per_view`` navigator-handover
  draws per start-view draw (the ``disambig_nav_*`` box centred 0.9 m towards the counter from
  the start view), kept only where the target fixture is visible;
* ``close_drawer_disambig`` (appendix A): per side, 65 % around the two-drawer view pose
  (``task.view_pose()``, +-0.2 m box, +-15 deg) and 35 % around the named drawer's oracle
  (+-0.2 m, +-15 deg). View-pose observations are rendered once and paired with both prompts
  (each with its own target), so every such observation carries the left/right contrast; plus
  twice as many navigator-handover draws (``disambig_nav_*``: up to 1.7 m towards the counter, +-2 m
  along it, +-90 deg), kept only where a drawer is visible and paired with the visible drawers'
  prompts, because that is where the semantic navigator stops.

Weights ``w``: 1 where the fixed policy succeeds from the target ``x1``, 0.3 otherwise
(:func:`moflo.corpus.join_rollout_weights`). Corpora are written with ``w = 1`` (metadata
``weights_source``: :data:`NO_ROLLOUTS`); :mod:`moflo.train` joins the policy rollouts
(``ovmm data rollouts``, :mod:`moflo.outcomes`) when it loads a corpus, so new rollouts need no
re-rendering.

Frame: observations are stored as base-frame clouds (back-projected at ``x0``) and poses as
world-frame ``[x_m, y_m, heading_rad]``; :meth:`~moflo.corpus.PlacementData.encoded_poses` converts
the poses to the robot-centric encoding of :mod:`moflo.pose` (relative to ``x0``) at load time.

Storage: one compressed ``.npz`` per split (``train``, ``val`` by scene, ``heldout`` on the
held-out layouts) in the format of :mod:`moflo.corpus` (the arrays of its ``PlacementData``
and a JSON ``meta`` record: tasks, layouts, the x0 distribution, counts, seed, command). Token
caches (:mod:`moflo.tokens`) store frozen Point-BERT tokens per observation and text tokens per
paraphrase beside a corpus, keyed by the encoder's weights hash.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from moflo.config import MoFloConfig, get_config
from moflo.corpus import NO_ROLLOUTS, SUCCESS_WEIGHT, counts, refresh_corpus_file, save_corpus, split_by_scene
from moflo.pointbert import prepare_points
from moflo.settings import DISAMBIG_TASKS
from ovmm.world.camera import backproject, is_visible
from ovmm.world.geometry import BasePose, wrap_angles
from ovmm.world.kitchen import Kitchen, build_kitchen, facing_pose
from ovmm.world.layouts import HELDOUT_LAYOUTS, TRAIN_LAYOUTS
from ovmm.world.sampler import collision_free
from ovmm.world.tasks import START_VIEW_STANDOFF_M, Task, TaskInstance, get_task

log = logging.getLogger(__name__)

MAIN_TASKS = (
    "turn_on_microwave",
    "close_drawer",
    "close_single_door",
    "turn_on_sink_faucet",
    "turn_on_stove",
)

DISAMBIG_TASK, DISAMBIG_THREE_TASK = DISAMBIG_TASKS
TRAIN_STYLES = (0, 1, 2)
_MAX_DRAW_ROUNDS = 50
PARTS = ("main", "disambig", "heldout")


@dataclass(frozen=True)
class PoseBox:
    """Uniform box of query poses in a centre pose's own frame.

    Attributes:
        forward_half_m: Half range along the centre's heading (towards / away from the counter).
        lateral_half_m: Half range across it (along the counter).
        heading_half_rad: Half range of the heading offset.
    """

    forward_half_m: float
    lateral_half_m: float
    heading_half_rad: float

    def sample(self, centre: BasePose, rng: np.random.Generator, n: int) -> np.ndarray:
        """N x 3 world poses ``[x_m, y_m, heading_rad]``."""
        local = np.column_stack(
            [
                rng.uniform(-self.forward_half_m, self.forward_half_m, n),
                rng.uniform(-self.lateral_half_m, self.lateral_half_m, n),
            ]
        )
        xy = centre.to_world(local)
        return np.column_stack(
            [xy, wrap_angles(centre.heading_rad
                             + rng.uniform(-self.heading_half_rad, self.heading_half_rad, n))]
        )


@dataclass(frozen=True)
class QueryDistribution:
    """Where query poses ``x0`` come from (see the module docstring).

    Attributes:
        oracle_share: Share of main-task draws around the oracle; the rest are around the start view.
        around_oracle: Box around the oracle pose (main tasks).
        around_view: Box around the 1.5 m start-view pose (main tasks).
        view_standoff_m: Stand-off of the main tasks' start view.
        disambig_view_share: Share of a disambiguation prompt's draws around the view pose.
        disambig_box: Box of the disambiguation draws (around the view pose and the named oracle).
        disambig_nav_per_view: Navigator-handover draws per view-pose draw (0 turns them off).
        main_nav_per_view: The same for the main tasks, per start-view draw, with the same box
            centred ``disambig_nav_forward_m`` towards the counter from the start view; each is
            kept only where the target fixture is visible.
        disambig_nav_forward_m: How far towards the counter the handover box's centre sits from the
            view pose.
        disambig_nav_box: Box of the handover draws. Why: the semantic navigator stops at a
            memory view (0.5 m grid, 8 headings) that shows the named drawer, measured 0.3-1.8 m
            towards the counter, up to 2 m along it and 45-90 deg off the counter-facing heading;
            a placer must have seen such views. Draws that show none of the drawers (>= 0.5 % of
            the image) are re-drawn; each is paired only with the prompts of drawers it shows.
    """

    oracle_share: float = 0.5
    around_oracle: PoseBox = PoseBox(0.4, 0.5, math.radians(30.0))
    around_view: PoseBox = PoseBox(0.3, 0.3, math.radians(25.0))
    view_standoff_m: float = START_VIEW_STANDOFF_M
    disambig_view_share: float = 0.65
    disambig_box: PoseBox = PoseBox(0.2, 0.2, math.radians(15.0))
    disambig_nav_per_view: float = 2.0
    disambig_nav_forward_m: float = 0.9
    disambig_nav_box: PoseBox = PoseBox(0.8, 2.0, math.radians(90.0))
    main_nav_per_view: float = 1.0

    def to_dict(self) -> dict:
        """JSON-ready form (angles also in degrees)."""
        d = asdict(self)
        for key in ("around_oracle", "around_view", "disambig_box", "disambig_nav_box"):
            d[key]["heading_half_deg"] = math.degrees(d[key]["heading_half_rad"])
        return d


def draw_free_poses(
    box: PoseBox, centre: BasePose, kitchen: Kitchen, footprint, rng: np.random.Generator, n: int
) -> np.ndarray:
    """``n`` collision-free N x 3 poses from ``box`` around ``centre`` (rejection sampling).

    Raises:
        RuntimeError: Fewer than ``n`` free poses after many rounds (the box is mostly blocked).
    """
    found: list[np.ndarray] = []
    count = 0
    for _ in range(_MAX_DRAW_ROUNDS):
        poses = box.sample(centre, rng, 4 * max(n - count, 1))
        ok = poses[collision_free(poses, kitchen.occupancy, footprint)]
        found.append(ok)
        count += len(ok)
        if count >= n:
            return np.concatenate(found)[:n]
    raise RuntimeError(
        f"only {count} of {n} collision-free poses around {centre} in layout {kitchen.layout_id} ({box})"
    )


def training_paraphrases(task: Task, inst: TaskInstance, pool: str = "train") -> list[str]:
    """Every paraphrase of ``pool`` for an instance, filled with the instance's slots (burner, side)."""
    return task.paraphrases(inst, pool)


@dataclass
class _Builder:
    """Accumulates observations and tuples while rendering."""

    num_points: int
    rng: np.random.Generator
    #: Point subsets kept per observation; the extra ones come from their own stream (below).
    subsets: int = 1
    seed: int = 0
    points: list[np.ndarray] = field(default_factory=list)
    points_extra: list[np.ndarray] = field(default_factory=list)
    obs_rows: list[dict] = field(default_factory=list)
    tuple_rows: list[dict] = field(default_factory=list)

    def add_observation(
        self, env, pose_xyh: np.ndarray, task: str, layout: int, style: int, scene: str, centre: str
    ) -> int:
        env.set_base_pose(BasePose.from_array(pose_xyh))
        return self.add_frame(env.render_ego(), pose_xyh, task, layout, style, scene, centre)

    def add_frame(
        self, frame, pose_xyh: np.ndarray, task: str, layout: int, style: int, scene: str, centre: str
    ) -> int:
        cloud = backproject(frame)
        self.points.append(prepare_points(cloud, self.num_points, self.rng).astype(np.float16))
        if self.subsets > 1:
            # Own stream per observation: subset 0 and every later draw are those of a one-subset corpus.
            extra_rng = np.random.default_rng([self.seed, 1, len(self.obs_rows)])
            self.points_extra.append(np.stack([prepare_points(cloud, self.num_points, extra_rng)
                                               for _ in range(self.subsets - 1)]).astype(np.float16))
        self.obs_rows.append(
            {
                "task": task,
                "layout": layout,
                "style": style,
                "scene": scene,
                "x0_xyh": np.asarray(pose_xyh, dtype=np.float64),
                "centre": centre,
            }
        )
        return len(self.obs_rows) - 1

    def add_tuples(self, obs: int, texts: list[str], target: str, x1: BasePose) -> None:
        for text in texts:
            self.tuple_rows.append({"obs": obs, "text": text, "target": target, "x1_xyh": x1.as_array()})


def _instance(task: Task, rng: np.random.Generator, target: str, pool: str) -> TaskInstance:
    return task.sample(rng, pool, target=target)


def _render_main(
    b: _Builder,
    env,
    state0: np.ndarray,
    task: Task,
    layout: int,
    style: int,
    n_x0: int,
    dist: QueryDistribution,
    pool: str,
    footprint,
) -> None:
    kitchen = task.kitchen
    for fixture in task.candidates():
        scene = f"{task.name}/l{layout}/s{style}/{fixture.name}"
        n_oracle = int(round(dist.oracle_share * n_x0))
        inst = _instance(task, b.rng, fixture.name, pool)
        oracle = task.oracle_pose(fixture, inst.target_role)
        view = facing_pose(fixture, kitchen, dist.view_standoff_m)
        draws = [
            ("oracle", p)
            for p in draw_free_poses(dist.around_oracle, oracle, kitchen, footprint, b.rng, n_oracle)
        ]
        draws += [
            ("view", p)
            for p in draw_free_poses(dist.around_view, view, kitchen, footprint, b.rng, n_x0 - n_oracle)
        ]
        for centre, pose in draws:
            inst = _instance(task, b.rng, fixture.name, pool)  # fresh start state (and burner) per view
            env.set_state(state0)
            task.apply(env, inst)
            obs = b.add_observation(env, pose, task.name, layout, style, scene, centre)
            b.add_tuples(
                obs,
                training_paraphrases(task, inst, pool),
                fixture.name,
                task.oracle_pose(fixture, inst.target_role),
            )

        def pair(obs, shown, fixture=fixture):
            inst = _instance(task, b.rng, fixture.name, pool)
            b.add_tuples(obs, training_paraphrases(task, inst, pool), fixture.name,
                         task.oracle_pose(fixture, inst.target_role))

        n_nav = int(round(dist.main_nav_per_view * (n_x0 - n_oracle)))
        _nav_draws(b, env, state0, task, layout, style, scene, view, [fixture], fixture.name, n_nav, dist,
                   pool, footprint, pair)


def _render_disambig(
    b: _Builder,
    env,
    state0: np.ndarray,
    task: Task,
    layout: int,
    style: int,
    n_view: int,
    n_side: int,
    dist: QueryDistribution,
    pool: str,
    footprint,
    exact_view: bool,
) -> None:
    kitchen = task.kitchen
    scene = f"{task.name}/l{layout}/s{style}"
    view = task.view_pose()
    fixtures = task.candidates()
    oracles = {f.name: task.oracle_pose(f, "slide") for f in fixtures}
    view_poses = draw_free_poses(dist.disambig_box, view, kitchen, footprint, b.rng, n_view)
    if exact_view:
        view_poses[0] = view.as_array()  # the midpoint itself, where only language can decide
    draws = [
        ("view_exact" if exact_view and i == 0 else "view", p, [f.name for f in fixtures])
        for i, p in enumerate(view_poses)
    ]
    for f in fixtures:
        draws += [
            ("oracle", p, [f.name])
            for p in draw_free_poses(dist.disambig_box, oracles[f.name], kitchen, footprint, b.rng, n_side)
        ]
    for centre, pose, targets in draws:
        inst = _instance(task, b.rng, fixtures[0].name, pool)  # opens every drawer of the run
        env.set_state(state0)
        task.apply(env, inst)
        obs = b.add_observation(env, pose, task.name, layout, style, scene, centre)
        for target in targets:
            tinst = _instance(task, b.rng, target, pool)
            b.add_tuples(obs, training_paraphrases(task, tinst, pool), target, oracles[target])
    def pair(obs, shown):
        for target in shown:
            tinst = _instance(task, b.rng, target, pool)
            b.add_tuples(obs, training_paraphrases(task, tinst, pool), target, oracles[target])

    n_nav = int(round(dist.disambig_nav_per_view * n_view))
    _nav_draws(b, env, state0, task, layout, style, scene, view, fixtures, fixtures[0].name, n_nav, dist,
               pool, footprint, pair)


def _nav_draws(b: _Builder, env, state0: np.ndarray, task: Task, layout: int, style: int, scene: str,
               view: BasePose, fixtures, start_target: str, n_nav: int, dist: QueryDistribution, pool: str,
               footprint, pair) -> None:
    """Render ``n_nav`` navigator-handover observations; ``pair(obs, shown names)`` adds their tuples.

    The draws come from ``disambig_nav_box`` around a point ``disambig_nav_forward_m`` ahead of
    ``view``; one is kept only where one of ``fixtures`` is visible.
    """
    nav_xy = view.to_world(np.array([[dist.disambig_nav_forward_m, 0.0]]))[0]
    nav_centre = BasePose(float(nav_xy[0]), float(nav_xy[1]), view.heading_rad)
    kept, box = 0, dist.disambig_nav_box
    for _ in range(_MAX_DRAW_ROUNDS):
        if kept >= n_nav:
            break
        for pose in draw_free_poses(box, nav_centre, task.kitchen, footprint, b.rng, n_nav - kept):
            inst = _instance(task, b.rng, start_target, pool)
            env.set_state(state0)
            task.apply(env, inst)
            env.set_base_pose(BasePose.from_array(pose))
            frame = env.render_ego()
            shown = [f.name for f in fixtures if is_visible(f.name, frame)]
            if not shown:
                continue
            obs = b.add_frame(frame, pose, task.name, layout, style, scene, "nav")
            kept += 1
            pair(obs, shown)


def disambig_counts(n_per_prompt: int, view_share: float) -> tuple[int, int]:
    """(view-pose renders, renders per side around its oracle) giving ``view_share`` per prompt."""
    n_view = int(round(view_share * n_per_prompt))
    return n_view, n_per_prompt - n_view


def render_corpus(
    tasks: tuple[str, ...],
    layouts: tuple[int, ...],
    styles: tuple[int, ...],
    n_x0: int,
    seed: int,
    num_points: int,
    dist: QueryDistribution | None = None,
    pool: str = "train",
    exact_view: bool = False,
    log=None,
    subsets: int = 1,
) -> dict[str, np.ndarray]:
    """Render every scene of ``tasks`` x ``layouts`` x ``styles`` and pair observations with paraphrases.

    Args:
        tasks: Task names (main tasks and/or disambiguation tasks).
        layouts: Layout ids.
        styles: Style ids; each (layout, style) is one environment.
        n_x0: Query poses per main-task target fixture and style, or per disambiguation prompt
            and style (split 65/35 between the view pose and the named oracle).
        seed: Generation seed.
        num_points: Points kept per observation (the config's ``visual.num_points``).
        dist: Query-pose distribution (default :class:`QueryDistribution`).
        pool: Instruction pool whose paraphrases are paired.
        exact_view: For the disambiguation tasks, make the first view-pose draw the view pose itself.
        log: Optional callable taking a progress line.
        subsets: Independent point subsets drawn per observation; the first is ``points``, the
            others ``points_extra`` (n_obs, subsets - 1, P, 6), for training a head that meets a
            fresh subset at run time (``TrainSettings.random_subset``) and for measuring its spread.

    Returns:
        The arrays of a corpus (see :class:`~moflo.corpus.PlacementData`), without ``meta``.
    """
    from ovmm.world.env import ROBOT_FOOTPRINT, make_env  # robosuite: only when rendering

    dist = dist or QueryDistribution()
    if subsets < 1:
        raise ValueError(f"subsets must be at least 1, got {subsets}")
    b = _Builder(num_points, np.random.default_rng(seed), subsets, seed)
    for layout in layouts:
        for style in styles:
            env = make_env(layout, style)
            try:
                env.reset()
                # Restoring the reset state is exact and, unlike reset(), keeps the ego renderer alive.
                state0 = env.get_state()
                for name in tasks:
                    task = get_task(name, env.kitchen)
                    t0 = time.perf_counter()
                    n_before = len(b.obs_rows)
                    if name in DISAMBIG_TASKS:
                        n_view, n_side = disambig_counts(n_x0, dist.disambig_view_share)
                        _render_disambig(
                            b,
                            env,
                            state0,
                            task,
                            layout,
                            style,
                            n_view,
                            n_side,
                            dist,
                            pool,
                            ROBOT_FOOTPRINT,
                            exact_view,
                        )
                    else:
                        _render_main(b, env, state0, task, layout, style, n_x0, dist, pool, ROBOT_FOOTPRINT)
                    if log:
                        log(
                            f"layout {layout} style {style} {name}: {len(b.obs_rows) - n_before} renders in "
                            f"{time.perf_counter() - t0:.1f} s"
                        )
            finally:
                env.close()
    return _arrays(b)


def _arrays(b: _Builder) -> dict[str, np.ndarray]:
    texts = sorted({r["text"] for r in b.tuple_rows})
    text_index = {t: i for i, t in enumerate(texts)}
    obs, tup = b.obs_rows, b.tuple_rows
    bounds = np.array([build_kitchen(r["layout"], r["style"]).bounds_m for r in obs], dtype=np.float64)
    x0 = np.stack([r["x0_xyh"] for r in obs]) if obs else np.zeros((0, 3))
    x1 = np.stack([r["x1_xyh"] for r in tup]) if tup else np.zeros((0, 3))
    tobs = np.array([r["obs"] for r in tup], dtype=np.int32)
    extra = {}
    if b.subsets > 1:
        extra["points_extra"] = (np.stack(b.points_extra) if b.points_extra
                                 else np.zeros((0, b.subsets - 1, b.num_points, 6), np.float16))
    return {
        "points": np.stack(b.points) if b.points else np.zeros((0, b.num_points, 6), np.float16),
        "obs_task": np.array([r["task"] for r in obs], dtype=str),
        "obs_layout": np.array([r["layout"] for r in obs], dtype=np.int16),
        "obs_style": np.array([r["style"] for r in obs], dtype=np.int16),
        "obs_scene": np.array([r["scene"] for r in obs], dtype=str),
        "obs_centre": np.array([r["centre"] for r in obs], dtype=str),
        "obs_x0_xyh": x0,
        "obs_bounds_m": bounds,
        "texts": np.array(texts, dtype=str),
        "tuple_obs": tobs,
        "tuple_text": np.array([text_index[r["text"]] for r in tup], dtype=np.int32),
        "tuple_target": np.array([r["target"] for r in tup], dtype=str),
        "tuple_x1_xyh": x1,
        "tuple_weight": np.full(len(tup), SUCCESS_WEIGHT, dtype=np.float32),
        **extra,
    }


# -- command line ---------------------------------------------------------------------------------


def generate(
    out_dir: str | Path,
    config: MoFloConfig,
    n_x0: int,
    n_x0_disambig: int,
    n_x0_heldout: int,
    seed: int,
    val_share: float = 0.1,
    layouts: tuple[int, ...] = TRAIN_LAYOUTS,
    heldout_layouts: tuple[int, ...] = HELDOUT_LAYOUTS,
    styles: tuple[int, ...] = TRAIN_STYLES,
    tasks: tuple[str, ...] = MAIN_TASKS,
    parts: tuple[str, ...] = PARTS,
    command: str = "",
    log=print,
    dist: QueryDistribution | None = None,
    subsets: int = 1,
) -> dict[str, str]:
    """Render the main, disambiguation and held-out corpora (``parts``) into ``out_dir``; name -> sha256.

    Files: ``main_train.npz`` / ``main_val.npz`` (five tasks, training layouts, split by scene),
    ``disambig_train.npz`` / ``disambig_val.npz`` (two-drawer task), ``heldout.npz`` (five tasks
    and both disambiguation tasks on the held-out layouts, style 0, the first disambiguation
    view draw being the midpoint view pose itself). Parts are independent (separate seeds), so
    they may run in parallel processes; each writes ``manifest_<part>.json``. ``subsets``: point
    subsets per observation (:func:`render_corpus`).
    """
    out_dir = Path(out_dir)
    dist = dist or QueryDistribution()
    base_meta = {
        "config": config.name,
        "num_points": config.visual.num_points,
        "seed": seed,
        "x0_distribution": dist.to_dict(),
        "command": command,
        "weights_source": NO_ROLLOUTS,
        "instruction_pool": "train",
        "point_subsets": subsets,
    }
    hashes = {}
    for name, task_set, n, sub_seed in (
        ("main", tasks, n_x0, seed),
        ("disambig", (DISAMBIG_TASK,), n_x0_disambig, seed + 2),
    ):
        if name not in parts:
            continue
        rng = np.random.default_rng(sub_seed + 100)
        arrays = render_corpus(
            task_set, layouts, styles, n, sub_seed, config.visual.num_points, dist, log=log, subsets=subsets
        )
        train, val, val_scenes = split_by_scene(arrays, val_share, rng)
        meta = {
            **base_meta,
            "tasks": list(task_set),
            "layouts": list(layouts),
            "styles": list(styles),
            "x0_per_unit": n,
            "val_share": val_share,
            "val_scenes": val_scenes,
        }
        hashes[f"{name}_train"] = save_corpus(
            out_dir / f"{name}_train.npz", train, {**meta, "split": "train"}
        )
        hashes[f"{name}_val"] = save_corpus(out_dir / f"{name}_val.npz", val, {**meta, "split": "val"})
        log(f"{name}: {counts(train)['tuples']} train / {counts(val)['tuples']} val tuples")
    if "heldout" in parts:
        arrays = render_corpus(
            (*tasks, *DISAMBIG_TASKS),
            heldout_layouts,
            (0,),
            n_x0_heldout,
            seed + 3,
            config.visual.num_points,
            dist,
            exact_view=True,
            log=log,
            subsets=subsets,
        )
        meta = {
            **base_meta,
            "tasks": [*tasks, *DISAMBIG_TASKS],
            "layouts": list(heldout_layouts),
            "styles": [0],
            "x0_per_unit": n_x0_heldout,
            "split": "heldout",
        }
        hashes["heldout"] = save_corpus(out_dir / "heldout.npz", arrays, meta)
    for part in parts:
        own = {k: v for k, v in hashes.items() if k.startswith(part)}
        (out_dir / f"manifest_{part}.json").write_text(json.dumps({"sha256": own, **base_meta}, indent=2))
    return hashes


def main(argv: list[str] | None = None) -> int:
    """``ovmm data placement``: render the placement corpora."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # progress lines
    from ovmm.bootstrap import prepare_process

    prepare_process()
    p = argparse.ArgumentParser(prog="moflo.data", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/moflo_data", help="output folder")
    p.add_argument("--config", default="cpu_small")
    p.add_argument("--x0", type=int, default=10, help="query poses per main-task target and style")
    p.add_argument(
        "--disambig-nav-per-view", type=float, default=QueryDistribution.disambig_nav_per_view,
        help="navigator-handover draws per view-pose draw of the disambiguation corpus",
    )
    p.add_argument(
        "--main-nav-per-view", type=float, default=QueryDistribution.main_nav_per_view,
        help="navigator-handover draws per start-view draw of the main tasks' corpora",
    )
    p.add_argument(
        "--x0-disambig", type=int, default=20, help="query poses per disambiguation prompt and style"
    )
    p.add_argument("--x0-heldout", type=int, default=4, help="query poses per held-out target (or prompt)")
    p.add_argument("--layouts", type=int, nargs="+", default=list(TRAIN_LAYOUTS))
    p.add_argument("--styles", type=int, nargs="+", default=list(TRAIN_STYLES))
    p.add_argument("--val-share", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    p.add_argument("--point-subsets", type=int, default=1,
                   help="independent point subsets kept per observation (the first is the 1-subset draw)")
    p.add_argument(
        "--refresh-targets",
        action="store_true",
        help="do not render: recompute x1 of the corpora in --out from the current oracle poses",
    )
    args = p.parse_args(argv)
    if args.point_subsets < 1:
        p.error(f"--point-subsets must be at least 1, got {args.point_subsets}")
    if args.refresh_targets:
        note = (
            "x1 recomputed from the current ovmm.world.tasks oracle stand-offs; x0 draws keep their centres"
        )
        res = {
            f.name: refresh_corpus_file(f, note)
            for f in sorted(Path(args.out).glob("*.npz"))
            if ".tokens-" not in f.name
        }
        print(json.dumps(res, indent=2))
        return 0
    command = " ".join(["python -m moflo.data", *(argv if argv is not None else sys.argv[1:])])
    t0 = time.perf_counter()
    hashes = generate(
        args.out,
        get_config(args.config),
        args.x0,
        args.x0_disambig,
        args.x0_heldout,
        args.seed,
        args.val_share,
        tuple(args.layouts),
        styles=tuple(args.styles),
        parts=tuple(args.parts),
        dist=replace(QueryDistribution(), disambig_nav_per_view=args.disambig_nav_per_view,
                     main_nav_per_view=args.main_nav_per_view),
        command=command,
        log=log.info,
        subsets=args.point_subsets,
    )
    print(json.dumps({"seconds": round(time.perf_counter() - t0, 1), "sha256": hashes}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
