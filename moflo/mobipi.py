"""Mobi-π (Yang et al., 2025) as a baseline: Bayesian optimisation over rendered candidate base poses.

Mobi-π reconstructs the scene as a 3D Gaussian-splatting field, renders the view from candidate
base poses and scores each by how similar it looks to the first frames of the policy's training
demonstrations (DINO features), searching the pose by Bayesian optimisation. Here, stated plainly:

* **Reconstruction**: the simulator's own renderer of the scene *as captured* stands in for the
  3DGS field (``context.views``, :meth:`ovmm.world.env.OvmmKitchen.render_ego_at`): each candidate
  is an ego frame rendered from that pose with the fixtures as they stand, the state restored
  after; the robot never moves. It is an ideal reconstruction (no splatting artefacts).
* **Features**: the learned retriever's image tower (:mod:`nav.learned`, trained on our own
  kitchens) stands in for DINO: its grid feature map (1x1 projection of the last CNN map,
  flattened, unit length) over RGB-D at 96 px, before the text-aligned projection, so where
  things stand in the image counts.
* **References**: ego frames at the start of the policy's training demonstrations, rendered from
  the demonstrations' own start distribution (:data:`manip.demos.BASE_POSE_DISTRIBUTION` around
  the expert start pose, fixtures from the task's sample) on the training layouts 0-4, style 0
  (``ovmm data mobipi`` writes them; shipped in ``artifacts/mobipi/``).
* **Score** of a candidate: the mean of its ``top_k`` best cosines to the task's reference
  features, plus ``visibility_weight`` if a fixture the task may act on (every candidate of the
  task, whichever the instruction names: the detector's part, read from the render's
  segmentation) covers at least :data:`~ovmm.world.camera.MIN_VISIBLE_PIXEL_SHARE` of the view.
  Candidates whose footprint collides are never rendered (Mobi-π's collision term).
* **Search**: ``n_initial`` collision-free candidates uniform over the kitchen floor and heading,
  then ``n_optimised`` more proposed by optuna's TPE sampler, ``batch_size`` per round (the
  paper's budget: 2 500 + 500). TPE rather than a Gaussian process: it is Bayesian optimisation
  whose cost grows linearly with the trials, while a GP's grows with their cube, and at 3 000
  observations the GP fit would cost more than the renders (``sampler: gp`` is there for small
  budgets; ``sampler: random`` draws the second stage at random too, the ablation).

Instruction-agnostic, as in the paper: the instruction is never read, the disambiguation tasks use
the CloseDrawer references, and the search is seeded per scene (layout, style, which fixtures
stand open), so both prompts of one scene state get the same pose. A decision renders thousands of
frames: it logs its progress, stops at ``time_budget_s`` if set (the best so far wins, the record
says so), and an interrupted decision leaves the simulator as it was (a run resumes as any other).
"""

from __future__ import annotations

import json
import logging
import math
import time
import zlib
from pathlib import Path

import numpy as np
import torch

from moflo.placer import Placement, PlacementContext, Placer, register_placer
from moflo.settings import DISAMBIG_TASKS, MOBIPI_REFERENCES
from ovmm.world.camera import MIN_VISIBLE_PIXEL_SHARE, EgoFrame
from ovmm.world.geometry import BasePose
from ovmm.world.sampler import collision_free

log = logging.getLogger(__name__)

REFERENCE_FORMAT = "ovmm-mobipi-references/1"
#: The task whose references (and policy) an instruction-agnostic search uses, where it differs.
REFERENCE_TASK = dict.fromkeys(DISAMBIG_TASKS, "close_drawer")
#: Tasks the shipped references cover: the Table 1 tasks.
REFERENCE_TASKS = ("close_drawer", "close_single_door", "turn_on_microwave", "turn_on_sink_faucet",
                   "turn_on_stove")
#: Value told to the optimiser for a proposal whose footprint collides (never rendered).
COLLISION_SCORE = -1.0
#: Candidates rendered per call of the scene renderer (the state is restored after each call).
RENDER_CHUNK = 50


def reference_task(task_name: str) -> str:
    """The task whose demonstrations a search for ``task_name`` compares against."""
    return REFERENCE_TASK.get(task_name, task_name)


# -- reference frames ---------------------------------------------------------------------------
def build_references(tasks, layouts, per_layout: int, seed: int = 0, progress: bool = True) -> dict:
    """Ego frames at the start of demonstrations, per task: the arrays a references file holds.

    For each (task, layout), ``per_layout`` start states drawn as :func:`manip.demos.generate_demos`
    draws them (the task's sample with the training pool, then a base pose from
    :data:`~manip.demos.BASE_POSE_DISTRIBUTION` around the expert start pose), seeded by
    ``(seed, task index, layout, k)``; the ego frame there is kept at the retriever's stored size.
    """
    from manip.demos import BASE_POSE_DISTRIBUTION, STYLE_ID, sample_base_pose
    from manip.experts import expert_start_pose
    from nav.retriever_data import resize_views
    from ovmm.world.env import make_env
    from ovmm.world.tasks import TASKS, get_task

    out: dict[str, np.ndarray] = {}
    for layout in layouts:
        env = make_env(layout, STYLE_ID)
        try:
            for ti, name in enumerate(tasks):
                if name not in TASKS:
                    raise ValueError(f"unknown task {name!r}; valid tasks: {sorted(TASKS)}")
                rgb, depth, poses = [], [], []
                for k in range(per_layout):
                    rng = np.random.default_rng([seed, ti, layout, k])
                    env.reset()
                    task = get_task(name, env.kitchen)
                    inst = task.sample(rng, "train")
                    task.apply(env, inst)
                    centre = expert_start_pose(task, task.target_fixture(inst), inst.target_role)
                    pose = sample_base_pose(centre, rng)
                    env.set_base_pose(pose)
                    frame = env.render_ego()
                    r, d = resize_views(frame.rgb[None], frame.depth_m[None])
                    rgb.append(r[0])
                    depth.append(d[0])
                    poses.append(pose.as_array())
                for key, arr in (("rgb", rgb), ("depth_m", depth), ("pose", poses)):
                    full = f"{name}/{key}"
                    arr = np.stack(arr)
                    out[full] = arr if full not in out else np.concatenate([out[full], arr])
                out[f"{name}/layout"] = np.concatenate([out.get(f"{name}/layout", np.zeros(0, np.int16)),
                                                        np.full(per_layout, layout, np.int16)])
                if progress:
                    log.info("references: layout %d, %s: %d frames", layout, name, per_layout)
        finally:
            env.close()
    meta = {"tasks": list(tasks), "layouts": list(layouts), "per_layout": per_layout, "seed": seed,
            "style": STYLE_ID, "start_distribution": BASE_POSE_DISTRIBUTION}
    out["format"] = np.array(REFERENCE_FORMAT)
    out["meta"] = np.array(json.dumps(meta))
    return out


def load_references(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Task -> (N, P, P, 3) uint8 RGB and (N, P, P) depth in metres, from a references file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mobipi references {str(path)!r} not found; make them with "
                                "`ovmm data mobipi`")
    with np.load(path) as z:
        if "format" not in z.files or str(z["format"]) != REFERENCE_FORMAT:
            got = str(z["format"]) if "format" in z.files else None
            raise ValueError(f"{path}: not a mobipi references file (format {got!r}, expected "
                             f"{REFERENCE_FORMAT!r})")
        tasks = json.loads(str(z["meta"]))["tasks"]
        return {t: (z[f"{t}/rgb"], z[f"{t}/depth_m"].astype(np.float32)) for t in tasks}


# -- the placer ---------------------------------------------------------------------------------
class ViewScorer:
    """Mobi-π's score of rendered views: similarity to the reference frames plus visibility.

    Args:
        references: Task -> reference views at the retriever's stored size (:func:`load_references`).
        retriever_weights: Learned-retriever checkpoint whose image tower gives the features.
        top_k: Best reference cosines averaged into the similarity.
        visibility_weight: Weight of the visibility term.
    """

    def __init__(self, references: dict, retriever_weights: str | Path | None = None, top_k: int = 3,
                 visibility_weight: float = 0.5):
        from nav.learned import DEFAULT_WEIGHTS, load_retriever

        self.model, self.model_id = load_retriever(retriever_weights or DEFAULT_WEIGHTS)
        self.references = references
        self.top_k = top_k
        self.visibility_weight = visibility_weight
        self._ref_features: dict[str, np.ndarray] = {}

    @torch.inference_mode()
    def features(self, rgb_small: np.ndarray, depth_small: np.ndarray) -> np.ndarray:
        """(N, D) unit grid features of views at the retriever's stored size."""
        from nav.learned import to_model_size, views_to_tensor

        cfg = self.model.config
        out = []
        for s in range(0, len(rgb_small), 64):
            x = views_to_tensor(*to_model_size(rgb_small[s:s + 64], depth_small[s:s + 64], cfg.image_px),
                                cfg.use_depth)
            g = self.model.grid(self.model.features(x)).flatten(1)
            out.append(torch.nn.functional.normalize(g, dim=-1).numpy())
        return np.concatenate(out)

    def frame_features(self, frames: list[EgoFrame]) -> np.ndarray:
        """(N, D) unit grid features of full-size ego frames (the retriever's two resizes)."""
        from nav.retriever_data import resize_views

        rgb, depth = resize_views(np.stack([f.rgb for f in frames]), np.stack([f.depth_m for f in frames]))
        return self.features(rgb, depth.astype(np.float32))

    def reference_features(self, task_name: str) -> np.ndarray:
        """(R, D) features of the task's reference frames (computed once)."""
        if task_name not in self._ref_features:
            if task_name not in self.references:
                raise ValueError(f"the mobipi references hold no frames of task {task_name!r}; they have "
                                 f"{sorted(self.references)} (add it with `ovmm data mobipi --tasks ...`)")
            self._ref_features[task_name] = self.features(*self.references[task_name])
        return self._ref_features[task_name]

    def score(self, frames: list[EgoFrame], task_name: str, visible_names: tuple[str, ...]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(score, similarity, visible) per frame."""
        refs = self.reference_features(task_name)
        sims = self.frame_features(frames) @ refs.T
        k = min(self.top_k, sims.shape[1])
        similarity = np.sort(sims, axis=1)[:, -k:].mean(1)
        visible = np.array([any(f.pixel_share(n) >= MIN_VISIBLE_PIXEL_SHARE for n in visible_names)
                            for f in frames])
        return similarity + self.visibility_weight * visible, similarity, visible


@register_placer("mobipi")
class MobiPiPlacer(Placer):
    """Mobi-π: the best-scored rendered candidate of a Bayesian-optimisation search (module docstring).

    Args:
        seed: Seed of the search (combined with the scene's id: one pose per scene state).
        n_initial: Random collision-free candidates rendered first.
        n_optimised: Candidates the optimiser proposes and that are rendered after them.
        batch_size: Proposals per optimiser round.
        sampler: ``tpe``, ``gp`` or ``random``.
        visibility_weight: Weight of the visibility term.
        top_k: Reference cosines averaged into the similarity.
        references: References file (default: the shipped one).
        retriever_weights: Image tower checkpoint (default: the shipped learned retriever).
        time_budget_s: Stop the search after this many seconds (None: the full budget).
        score_fn: Replaces the view score, ``(poses_xyh, frames) -> scores`` (tests: a synthetic
            score over a kitchen).
    """

    PRIVILEGED = ("views", "task_name", "scene_id")

    def __init__(self, seed: int = 0, n_initial: int = 2500, n_optimised: int = 500, batch_size: int = 20,
                 sampler: str = "tpe", visibility_weight: float = 0.5, top_k: int = 3,
                 references: str | Path | None = None, retriever_weights: str | Path | None = None,
                 time_budget_s: float | None = None, score_fn=None):
        super().__init__(seed)
        from moflo.settings import MOBIPI_SAMPLERS

        if sampler not in MOBIPI_SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; allowed: {list(MOBIPI_SAMPLERS)}")
        self.n_initial, self.n_optimised, self.batch_size = int(n_initial), int(n_optimised), int(batch_size)
        self.sampler = sampler
        self.time_budget_s = time_budget_s
        self.score_fn = score_fn
        self.scorer = None
        if score_fn is None:
            self.scorer = ViewScorer(load_references(references or MOBIPI_REFERENCES), retriever_weights,
                                     top_k, visibility_weight)

    # -- scoring ------------------------------------------------------------------------------
    def _score(self, poses: np.ndarray, context: PlacementContext, stats: dict) -> np.ndarray:
        t0 = time.perf_counter()
        frames = []
        for s in range(0, len(poses), RENDER_CHUNK):
            frames += context.views.render([BasePose.from_array(p) for p in poses[s:s + RENDER_CHUNK]])
        t1 = time.perf_counter()
        stats["render_s"] += t1 - t0
        stats["renders"] += len(poses)
        if self.score_fn is not None:
            scores = np.asarray(self.score_fn(poses, frames), dtype=np.float64)
            sim, vis = scores, np.zeros(len(poses), bool)
        else:
            task = reference_task(context.task_name)
            scores, sim, vis = self.scorer.score(frames, task, stats["visible_names"])
        stats["score_s"] += time.perf_counter() - t1
        stats["similarity"].append(sim)
        stats["visible"].append(vis)
        return scores

    def _initial(self, rng: np.random.Generator, context: PlacementContext) -> np.ndarray:
        x0, x1, y0, y1 = context.kitchen.bounds_m
        found, drawn = [], 0
        while sum(map(len, found)) < self.n_initial and drawn < 200 * self.n_initial:
            n = max(256, 2 * self.n_initial)
            cand = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n),
                                    rng.uniform(-math.pi, math.pi, n)])
            drawn += n
            found.append(cand[collision_free(cand, context.occupancy_map, context.robot_footprint)])
        poses = np.concatenate(found)[: self.n_initial]
        if len(poses) == 0:
            raise RuntimeError(f"layout {context.kitchen.layout_id}: no collision-free candidate pose found")
        return poses

    def place(self, observation, instruction, current_pose, context):
        """Search (instruction unused); return the best rendered candidate."""
        if context.views is None:
            raise ValueError("placer 'mobipi' renders candidate views and needs PlacementContext.views "
                             "(the scene renderer the harness passes); none was given")
        t_start = time.perf_counter()
        deadline = None if self.time_budget_s is None else t_start + self.time_budget_s
        rng = np.random.default_rng([self.seed, zlib.crc32(context.scene_id.encode())])
        stats = {"render_s": 0.0, "score_s": 0.0, "renders": 0, "similarity": [], "visible": [],
                 "visible_names": _visible_names(context)}
        poses = self._initial(rng, context)
        scores = []
        for s in range(0, len(poses), 10 * RENDER_CHUNK):  # chunked, so progress and the deadline show
            scores.append(self._score(poses[s:s + 10 * RENDER_CHUNK], context, stats))
            log.info("mobipi %s layout %d: initial %d/%d rendered, best %.3f", context.task_name,
                     context.kitchen.layout_id, stats["renders"], len(poses), max(map(np.max, scores)))
            if deadline is not None and time.perf_counter() > deadline:
                break
        scores = np.concatenate(scores)
        poses = poses[: len(scores)]
        t_initial = time.perf_counter() - t_start
        stopped, proposals = "budget", 0
        if self.n_optimised and (deadline is None or time.perf_counter() <= deadline):
            poses, scores, proposals, stopped = self._optimise(rng, context, poses, scores, stats, deadline)
        elif deadline is not None:
            stopped = "time_budget"
        best = int(np.argmax(scores))
        sim, vis = np.concatenate(stats["similarity"]), np.concatenate(stats["visible"])
        total_s = time.perf_counter() - t_start
        return Placement(
            BasePose.from_array(poses[best]), self.name, samples_xyh=poses, scores=scores,
            timings_ms={"initial": 1e3 * t_initial, "optimise": 1e3 * (total_s - t_initial),
                        "render": 1e3 * stats["render_s"], "score": 1e3 * stats["score_s"],
                        "total": 1e3 * total_s},
            info={"renders": stats["renders"], "proposals": proposals, "stopped": stopped,
                  "sampler": self.sampler, "best_score": float(scores[best]),
                  "best_similarity": float(sim[best]), "best_target_kind_visible": bool(vis[best]),
                  "reference_task": reference_task(context.task_name), "scene_id": context.scene_id,
                  "features": (None if self.scorer is None
                               else f"learned-retriever grid {self.scorer.model_id}"),
                  "reconstruction": "simulator renderer of the captured scene (stands in for 3DGS)"})

    def _optimise(self, rng, context, poses, scores, stats, deadline):
        """The Bayesian-optimisation stage; returns every rendered pose and score so far."""
        import optuna
        from optuna.distributions import FloatDistribution

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        x0, x1, y0, y1 = context.kitchen.bounds_m
        dists = {"x": FloatDistribution(x0, x1), "y": FloatDistribution(y0, y1),
                 "heading": FloatDistribution(-math.pi, math.pi)}
        seed = int(rng.integers(2**31 - 1))
        if self.sampler == "tpe":
            sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=0, multivariate=True,
                                                 constant_liar=True)
        elif self.sampler == "gp":
            sampler = optuna.samplers.GPSampler(seed=seed, n_startup_trials=0)
        else:
            sampler = optuna.samplers.RandomSampler(seed=seed)
        study = optuna.create_study(direction="maximize", sampler=sampler)
        study.add_trials([optuna.trial.create_trial(params={"x": p[0], "y": p[1], "heading": p[2]},
                                                    distributions=dists, value=float(v))
                          for p, v in zip(poses, scores, strict=True)])
        all_poses, all_scores = [poses], [scores]
        rendered, proposals, stopped = 0, 0, "budget"
        max_proposals = 20 * self.n_optimised + 100
        while rendered < self.n_optimised and proposals < max_proposals:
            if deadline is not None and time.perf_counter() > deadline:
                stopped = "time_budget"
                break
            n = min(self.batch_size, self.n_optimised - rendered)
            trials = [study.ask(dists) for _ in range(n)]
            proposals += n
            cand = np.array([[t.params["x"], t.params["y"], t.params["heading"]] for t in trials])
            free = collision_free(cand, context.occupancy_map, context.robot_footprint)
            values = np.full(n, COLLISION_SCORE)
            if free.any():
                values[free] = self._score(cand[free], context, stats)
                all_poses.append(cand[free])
                all_scores.append(values[free])
                rendered += int(free.sum())
            for t, v in zip(trials, values, strict=True):
                study.tell(t, float(v))
            if rendered and rendered % 100 < n:
                log.info("mobipi %s layout %d: optimised %d/%d rendered (%d proposed), best %.3f",
                         context.task_name, context.kitchen.layout_id, rendered, self.n_optimised, proposals,
                         max(map(np.max, all_scores)))
        if rendered < self.n_optimised and stopped == "budget":
            stopped = "proposal_limit"
        return np.concatenate(all_poses), np.concatenate(all_scores), proposals, stopped


def _visible_names(context: PlacementContext) -> tuple[str, ...]:
    """Fixtures the task may act on (all its candidates, whichever the instruction names)."""
    from ovmm.world.tasks import TASKS

    if context.task_name not in TASKS:
        return (context.target_fixture,) if context.target_fixture else ()
    return tuple(f.name for f in TASKS[context.task_name](context.kitchen).candidates())


# -- command line ---------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """``ovmm data mobipi``: render the reference frames and write them with a JSON card."""
    from ovmm.bootstrap import prepare_process

    prepare_process()
    import argparse
    import hashlib

    p = argparse.ArgumentParser(prog="ovmm data mobipi", description=main.__doc__)
    p.add_argument("--tasks", default=",".join(REFERENCE_TASKS),
                   help="comma-separated tasks (the disambiguation tasks use close_drawer's)")
    p.add_argument("--layouts", default="0,1,2,3,4")
    p.add_argument("--per-layout", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(MOBIPI_REFERENCES))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    layouts = [int(v) for v in args.layouts.split(",")]
    t0 = time.perf_counter()
    arrays = build_references(tasks, layouts, args.per_layout, args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out)
    card = {"file": out.name, "format": REFERENCE_FORMAT,
            "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
            "what": "ego frames at the start of the policy's demonstrations, per task (mobipi's references)",
            "command": "ovmm data mobipi " + " ".join(argv if argv is not None else []),
            **json.loads(str(arrays["meta"])),
            "frames_per_task": {t: int(len(arrays[f"{t}/rgb"])) for t in tasks},
            "image_px": int(arrays[f"{tasks[0]}/rgb"].shape[1]),
            "build_s": round(time.perf_counter() - t0, 1)}
    out.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    log.info("wrote %s (%d tasks, %.0f s)", out, len(tasks), card["build_s"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
