"""Training of MoFlo and its baselines on cached tokens, with per-epoch checkpoints, resume and selection.

The loop and the recipe's executor live here; the run's settings in :mod:`moflo.train_settings`,
the rows and batch targets in :mod:`moflo.batches`, validation in :mod:`moflo.validation` and the
shipped artifact in :mod:`moflo.checkpoint`.

MoFlo (``moflo``): ``x_t = (1 - t) x0 + t x1`` with ``t ~ Beta(1, 4)``, loss
``w || (x1_hat - x_t) / (1 - t) - (x1 - x0) ||^2`` with ``1 - t`` clipped at 1e-3
(:meth:`moflo.model.PoseModel.loss`); AdamW (weight decay 0.01) with a per-step cosine from
``lr`` to ``lr_min``, batch 128, gradient clip 1.0, seed 42. The frozen Point-BERT's tokens and the
text tokens come from a :func:`moflo.tokens.build_token_cache` file, so an epoch only runs the head.

Every epoch appends a JSON line to ``<out>/log.jsonl`` (train loss, validation loss and the
validation end-pose error of the Euler-integrated prediction), writes ``<out>/last.pt`` (model,
optimiser, epoch, best score: what :func:`train` resumes from) and, when the validation score
improves, ``<out>/best.pt`` (a :meth:`~moflo.model.PoseModel.save` checkpoint). The score is the
integrated end-pose error ``position_cm + heading_deg`` (1 cm weighs as much as 1 deg) for the
endpoint heads and the validation NLL for the N2M mixture head.

Policy rollouts (``TrainSettings.rollouts``, files of ``ovmm data rollouts``, :mod:`moflo.outcomes`)
are the success signal: every head's ``w`` is 1 where the fixed policy succeeds from the tuple's
target pose and 0.3 where it fails; N2M fits the successful start poses of the tuple's scene;
the score-only scorer is trained on the outcomes. Without rollouts the corpus weights are kept
and N2M and the scorer fall back to stand-ins (below), which their cards then name.

The N2M baseline is per task and instruction-agnostic: one ``n2m`` model per task with
``use_language=False``, one tuple per (observation, target), trained by NLL on successful poses:
each batch draws one of the scene's successful rollout poses per tuple. Without rollouts those
are the oracle poses jittered uniformly within the expert's demo distribution (+-5 cm in the
oracle's frame, +-5 deg).

Every pose is encoded relative to its capture pose ``x0`` (:mod:`moflo.pose`): ``x0`` is the origin
and ``x1`` is ``x0^-1 o x1``, positions in units of ``head.pose_scale_m``. The corpora's world-frame
poses are converted at load time (:meth:`moflo.corpus.PlacementData.encoded_poses`).

The ``score_only`` scorer is trained by BCE on rollout start poses and their outcomes, each batch
drawing per tuple a success or a failure of its scene half and half (where the scene has both).
Validation picks among candidates of the layout-aware sampler
(:func:`ovmm.world.sampler.layout_aware_candidates`, drawn once per tuple), as inference does.
Without rollouts its labels are *oracle proximity* (1 within ``scorer_tol_m`` and
``scorer_tol_rad`` of the task's oracle pose, else 0) on sampler candidates mixed half and half
with poses jittered around the oracle: :data:`SCORER_LABELS` says which in its card.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from moflo.batches import TokenSet, jitter_x1, load_token_set, rollout_batch, scorer_batch
from moflo.checkpoint import export_fp16, jsonable, load_pose_model
from moflo.config import MoFloConfig, config_diff, get_config
from moflo.corpus import arrays_sha256, has_extra_subsets
from moflo.data import DISAMBIG_TASK, MAIN_TASKS
from moflo.model import PoseModel
from moflo.outcomes import RolloutPools
from moflo.recipe import Recipe, RecipeError, ReflowRecipe, RunRecipe, load_recipe, plan
from moflo.train_settings import ROLLOUT_LABELS, SCORER_LABELS, TRAINING_ONLY_FIELDS, TrainSettings
from moflo.validation import validate
from ovmm.files import file_sha256
from ovmm.safe_load import load_weights_only

log = logging.getLogger(__name__)


def _teacher_targets(teacher: PoseModel, data: TokenSet, use_language: bool,
                     batch: int = 512, subset_mean: bool = False) -> torch.Tensor:
    """(n, 4) frozen ``teacher``'s t = 0 predictions for every tuple of ``data`` (reflow's ``f0``).

    With ``subset_mean`` the mean of its predictions over every point subset of the observation.
    """
    out = []
    subsets = range(data.point_subsets) if subset_mean else (0,)
    for i in range(0, len(data), batch):
        idx = torch.arange(i, min(i + batch, len(data)))
        out.append(torch.stack([teacher.teacher_targets(data.tokens(idx, use_language, k), data.x0[idx])
                                for k in subsets]).mean(0))
    return torch.cat(out)


def build_model(
    config: MoFloConfig,
    settings: TrainSettings,
    pointbert_path: str | Path | None,
    init_from: str | Path | None,
) -> PoseModel:
    """A fresh model of the settings' head with the pretrained Point-BERT, or one warm-started."""
    torch.manual_seed(settings.seed)
    cfg = config.with_head(settings.head_kind, use_language=settings.use_language)
    if init_from is not None:
        model = load_pose_model(init_from)
        diff = {k: v for k, v in config_diff(model.config, cfg).items() if k not in TRAINING_ONLY_FIELDS}
        if diff:
            lines = "; ".join(f"{k}: {a!r} (checkpoint) vs {b!r} (this training)"
                              for k, (a, b) in diff.items())
            raise ValueError(f"cannot warm-start from {init_from}: its config differs in {lines} "
                             f"(only {list(TRAINING_ONLY_FIELDS)} may change)")
        model.config = cfg  # the weights carry over; the training-only rules are this run's
        return model.train()
    model = PoseModel(cfg)
    if pointbert_path is not None:
        model.attach_pointbert(pointbert_path)  # referenced, not copied, by the checkpoints
    return model


def train(
    train_path: str | Path,
    val_path: str | Path,
    out_dir: str | Path,
    config: MoFloConfig,
    settings: TrainSettings,
    pointbert_path: str | Path | None = None,
    init_from: str | Path | None = None,
    resume: bool = True,
    log=print,
) -> dict:
    """Train one model; returns a summary (best epoch and its validation numbers, time, paths).

    Args:
        train_path: Training corpus (``.npz``).
        val_path: Validation corpus (split by scene).
        out_dir: Folder of ``log.jsonl``, ``last.pt`` and ``best.pt``.
        config: Model configuration (its head is replaced by the settings' kind).
        settings: Training settings.
        pointbert_path: Pretrained Point-BERT (ignored when warm-starting: it comes with the model).
        init_from: Pose-model checkpoint to warm-start from (same config).
        resume: Continue from ``out_dir/last.pt`` when it exists.
        log: Callable taking a progress line.
    """
    if not 0.0 <= settings.ema_decay < 1.0:  # before any loading: bad input fails at once
        raise ValueError(f"ema_decay must be in [0, 1), got {settings.ema_decay}")
    if settings.random_subset and Path(train_path).is_file() and not has_extra_subsets(train_path):
        raise ValueError(f"random_subset needs a corpus of several point subsets per observation; "
                         f"{train_path} has 1 (render it with `ovmm data placement --point-subsets K`, "
                         "K >= 2)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = build_model(config, settings, pointbert_path, init_from)
    if settings.reflow and (init_from is None or settings.head_kind != "moflo"):
        raise ValueError("reflow straightens a trained moflo model: pass init_from (--warm-start)")
    pools = RolloutPools.load(settings.rollouts) if settings.rollouts else None
    train_set = load_token_set(train_path, model, settings, pools=pools)
    val_set = load_token_set(val_path, model, settings, pools=pools)
    teacher_f0 = None
    if settings.reflow:  # the frozen copy the training starts from: its targets, once
        teacher_f0 = _teacher_targets(load_pose_model(init_from).eval(), train_set, settings.use_language,
                                      subset_mean=settings.random_subset)
    steps_per_epoch = math.ceil(len(train_set) / settings.batch)
    total = settings.epochs * steps_per_epoch
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)
    ratio = settings.lr_min / settings.lr
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: ratio + (1 - ratio) * 0.5 * (1 + math.cos(math.pi * min(s, total) / total))
    )
    ema = WeightAverage(model, settings.ema_decay) if settings.ema_decay else None
    start_epoch, best = 0, {"score": math.inf, "epoch": -1}
    last = out_dir / "last.pt"
    if resume and last.is_file():
        state = load_weights_only(last)
        # A field added since the run was written counts as equal where this run keeps its default.
        defaults = jsonable(asdict(TrainSettings()))
        saved = {**{k: v for k, v in defaults.items() if k not in state["settings"]}, **state["settings"]}
        if saved != jsonable(asdict(settings)):
            raise ValueError(f"{last} was written with other settings; pass resume=False or another out_dir")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        start_epoch, best = state["epoch"] + 1, state["best"]
        log(f"resumed from {last} at epoch {start_epoch}")
    meta_base = {
        "settings": jsonable(asdict(settings)),
        "train_sha256": file_sha256(train_path),
        "val_sha256": file_sha256(val_path),
        "train_tuples": len(train_set),
        "val_tuples": len(val_set),
        **({"rollouts": pools.summary(), "weights": train_set.weights_info} if pools else {}),
    }
    use_lang = settings.use_language
    model.train()
    t_start = time.perf_counter()
    for epoch in range(start_epoch, settings.epochs):
        t0 = time.perf_counter()
        gen = torch.Generator().manual_seed(settings.seed * 1000 + epoch)  # per epoch: resume reproduces it
        order = torch.randperm(len(train_set), generator=gen)
        total_loss = 0.0
        for s in range(steps_per_epoch):
            idx = order[s * settings.batch : (s + 1) * settings.batch]
            subset = (torch.randint(train_set.point_subsets, (len(idx),), generator=gen)
                      if settings.random_subset else 0)
            x1 = train_set.x1[idx]
            label = None
            if train_set.pool is not None:
                x1, label = rollout_batch(train_set, idx, settings, gen)
                label = label if settings.head_kind == "score_only" else None
            elif settings.head_kind == "score_only":
                x1, label = scorer_batch(train_set, idx, settings, gen)
            elif settings.x1_jitter_m or settings.x1_jitter_rad:
                x1 = jitter_x1(x1, train_set.scale_m, settings.x1_jitter_m, settings.x1_jitter_rad, gen)
            if teacher_f0 is not None:
                model.eval()  # no dropout: reflow regresses onto exact targets
                loss = model.reflow_loss(train_set.tokens(idx, use_lang, subset), train_set.x0[idx],
                                         teacher_f0[idx], train_set.weight[idx], gen,
                                         settings.reflow_path_points, settings.reflow_anchor_weight)
            else:
                loss = model.loss(train_set.tokens(idx, use_lang, subset), train_set.x0[idx], x1,
                                  train_set.weight[idx], label=label, generator=gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
            opt.step()
            sched.step()
            if ema is not None:
                ema.update()
            total_loss += float(loss.detach()) * len(idx)
        chosen = model if ema is None else ema.model  # what validation measures and best.pt keeps
        row = {
            "epoch": epoch,
            "train_loss": total_loss / len(train_set),
            "lr": sched.get_last_lr()[0],
            **validate(chosen, val_set, settings),
            "epoch_seconds": round(time.perf_counter() - t0, 2),
        }
        if row["score"] < best["score"]:
            best = {"score": row["score"], "epoch": epoch, **{k: row[k] for k in row if k.startswith("val_")}}
            chosen.save(out_dir / "best.pt", meta={**meta_base, "best": best})
        with open(out_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        torch.save(
            {
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "epoch": epoch,
                "best": best,
                "settings": jsonable(asdict(settings)),
                **({"ema": ema.state_dict()} if ema is not None else {}),
            },
            last,
        )
        log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    epochs_log = [json.loads(line) for line in (out_dir / "log.jsonl").read_text().splitlines()]
    return {
        "best": best,
        "out_dir": str(out_dir),
        "best_path": str(out_dir / "best.pt"),
        "epochs_run": len(epochs_log),
        "train_seconds_total": round(sum(r["epoch_seconds"] for r in epochs_log), 1),
        "seconds_this_run": round(time.perf_counter() - t_start, 1),
        **meta_base,
    }


class WeightAverage:
    """An exponential moving average of a model's trainable weights (:attr:`TrainSettings.ema_decay`)."""

    def __init__(self, model: PoseModel, decay: float):
        self.decay, self.steps = decay, 0
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        pairs = zip(self.model.parameters(), model.parameters(), strict=True)
        self._pairs = [(a, p) for a, p in pairs if p.requires_grad]

    @torch.no_grad()
    def update(self) -> None:
        """Move the average towards the current weights of the model it was made from."""
        self.steps += 1
        d = min(self.decay, self.steps / (9 + self.steps))  # early steps weigh more: no lag at the start
        for a, p in self._pairs:
            a.lerp_(p.detach(), 1.0 - d)

    def state_dict(self) -> dict:
        """The average and its step count (``last.pt``'s ``ema``)."""
        return {"steps": self.steps, "model": self.model.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` gave (resume)."""
        self.steps = int(state["steps"])
        self.model.load_state_dict(state["model"])


# -- command line ---------------------------------------------------------------------------------

N2M_TASKS = (*MAIN_TASKS, DISAMBIG_TASK)
#: The shipped reflow recipe, per round (``--lr-reflow``, ``--reflow-ema``, ``--epochs-reflow``,
#: ``--reflow-anchor-weight``): two rounds at a low lr without a weight average, then two at four
#: times the lr with an average and a lighter anchor, which straighten faster (the pilots:
#: ``docs/experiments.md``).
REFLOW_LR = (5e-5, 5e-5, 2e-4, 2e-4)
REFLOW_EMA = (0.0, 0.0, 0.999, 0.999)
REFLOW_EPOCHS = (30, 30, 60, 40)
REFLOW_ANCHOR_WEIGHT = (1.0, 1.0, 0.1, 0.1)
DEFAULT_ROLLOUTS = ("runs/rollouts",)


def rollout_files(paths) -> tuple[str, ...]:
    """Rollout files from files and folders (a folder: every ``*.jsonl`` in it, sorted)."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.jsonl"))
            if not found:
                raise FileNotFoundError(f"no *.jsonl rollout files in {p}; "
                                        "write them with `ovmm data rollouts`")
            out += [str(f) for f in found]
        elif p.is_file():
            out.append(str(p))
        else:
            raise FileNotFoundError(f"rollouts {p} not found; write them with `ovmm data rollouts --out "
                                    f"{p if p.suffix else p / 'rollouts.jsonl'}` or pass --no-rollouts")
    return tuple(out)
POSE_FRAME = ("robot-centric: every pose relative to the capture pose x0 (the base frame the cloud was "
              "back-projected in); x0 encodes as (0, 0, 1, 0), positions in units of head.pose_scale_m "
              "metres")


def per_round(values, k: int):
    """Round ``k``'s (1-based) value of a per-round option: its ``k``-th, or the last one given."""
    return values[min(k, len(values)) - 1]


def recipe_from_args(args: argparse.Namespace) -> Recipe:
    """The :class:`~moflo.recipe.Recipe` the flags of ``ovmm train placer`` describe (:func:`parse_args`)."""
    common = {"epochs": args.epochs, "lr": args.lr}
    with_rollouts = not args.no_rollouts
    reflow = None
    if args.reflow:
        rounds = range(1, args.reflow_rounds + 1)
        reflow = ReflowRecipe(epochs=[per_round(args.epochs_reflow, i) for i in rounds],
                              lr=[per_round(args.lr_reflow, i) for i in rounds],
                              ema=[per_round(args.reflow_ema, i) for i in rounds],
                              anchor_weight=[per_round(args.reflow_anchor_weight, i) for i in rounds],
                              batch=args.batch_reflow, path_points=args.reflow_path_points)
    runs = []
    if "moflo" in args.what:
        runs.append(RunRecipe(name="moflo", train="main_train.npz", val="main_val.npz", settings=common,
                              reflow=reflow))
    if "moflo_disambig" in args.what:
        runs.append(RunRecipe(name="moflo_disambig", train="disambig_train.npz", val="disambig_val.npz",
                              init_from="moflo", reflow=reflow,
                              settings={**common, "epochs": args.epochs_disambig, "lr": args.lr_disambig,
                                        "lr_min": 1e-5}))
    for kind in ("regression", "velocity_flow", "score_only"):
        if kind in args.what:
            runs.append(RunRecipe(name=kind, train="main_train.npz", val="main_val.npz",
                                  settings={**common, "head_kind": kind,
                                            "epochs": args.epochs_baseline}))
    if "n2m" in args.what:
        for task in args.tasks_n2m or N2M_TASKS:
            prefix = "disambig" if task == DISAMBIG_TASK else "main"
            runs.append(RunRecipe(
                name=f"n2m_{task}", train=f"{prefix}_train.npz", val=f"{prefix}_val.npz",
                settings={**common, "head_kind": "n2m", "use_language": False, "tasks": [task],
                          "one_per_observation": True, "epochs": args.epochs_n2m or args.epochs_baseline,
                          "lr": 3e-4,
                          # without rollouts: jittered oracle poses stand in for the successful ones
                          "x1_jitter_m": 0.0 if with_rollouts else 0.05,
                          "x1_jitter_rad": 0.0 if with_rollouts else math.radians(5.0)}))
    return Recipe(config=args.config, source_noise_m=args.source_noise_m,
                  source_noise_rad=args.source_noise_rad, pointbert=args.pointbert, data=args.data,
                  runs_dir=args.runs, artifacts=args.artifacts,
                  rollouts=list(args.rollouts) if with_rollouts else [], runs=runs)


def _init_path(spec, runs: Path) -> Path | None:
    """The checkpoint a run starts from: its ``init_from`` file, or that earlier run's ``best.pt``."""
    if spec.init_from is None:
        return None
    return Path(spec.init_from) if spec.init_from.endswith(".pt") else runs / spec.init_from / "best.pt"


def execute(recipe: Recipe, command: str, resume: bool = True, export: bool = True,
            warm_start: str | Path | None = None, log=print, only: list[str] | None = None) -> list[dict]:
    """Train every run of a recipe's :func:`~moflo.recipe.plan` in order and export each run's artifact.

    Args:
        recipe: The recipe.
        command: The command line, recorded in every card.
        resume: Continue a run from its ``last.pt``.
        export: Write each run's artifact and card (a reflowed run's: its last round's); False
            leaves only the runs' ``best.pt``, to be measured before shipping.
        warm_start: Runs folder of an earlier training: a run without ``init_from`` starts from
            its ``<name>/best.pt`` there.
        log: Progress lines.
        only: Train just these runs of the plan (reflow rounds by their run names, e.g.
            ``moflo_reflow4``), each starting from what its ``init_from`` left in the runs folder.

    Returns:
        The summaries of :func:`train`, in order.

    Raises:
        moflo.recipe.RecipeError: A name in ``only`` that the plan does not hold, or a run of
            ``only`` whose warm start is not in the runs folder (both before anything trains).
    """
    data, runs, art = Path(recipe.data), Path(recipe.runs_dir), Path(recipe.artifacts)
    config = get_config(recipe.config)
    noise = {k: v for k, v in (("source_noise_m", recipe.source_noise_m),
                               ("source_noise_rad", recipe.source_noise_rad)) if v is not None}
    if noise:
        config = replace(config, head=replace(config.head, **noise))
    specs = plan(recipe)
    if only is not None:
        names = [spec.name for spec in specs]
        unknown = [n for n in only if n not in names]
        if unknown:
            raise RecipeError(f"--only {unknown}: not runs of this recipe; its runs are {names}")
        specs = [spec for spec in specs if spec.name in only]
        for spec in specs:
            start = _init_path(spec, runs)
            earlier_run = spec.init_from is not None and not spec.init_from.endswith(".pt")
            if earlier_run and spec.init_from not in only and not start.is_file():
                raise RecipeError(f"run {spec.name} starts from {spec.init_from}'s {start}, which is not "
                                  f"there: train {spec.init_from} first (add it to --only) or drop --only")
    # The rollout files of every run to train are resolved before the first trains: a missing one
    # stops it at once (the other runs' files need not be there).
    specs = [replace(spec, settings=replace(spec.settings, rollouts=rollout_files(spec.settings.rollouts)))
             for spec in specs]
    summaries = []
    for spec in specs:
        settings = spec.settings
        init_from = _init_path(spec, runs)
        if init_from is None and warm_start:
            init_from = Path(warm_start) / spec.name / "best.pt"
        log(f"== {spec.name}: {settings} (init from {init_from or 'scratch'})")
        summary = train(data / spec.train_file, data / spec.val_file, runs / spec.name, config, settings,
                        recipe.pointbert, init_from, resume=resume, log=log)
        summaries.append(summary)
        if not export:
            continue
        card = {
            "command": command,
            "run": spec.name,
            "pose_frame": POSE_FRAME,
            "pointbert": recipe.pointbert,
            "pointbert_sha256": file_sha256(recipe.pointbert),
            "data": {f: file_sha256(data / f) for f in (spec.train_file, spec.val_file)},
            "data_arrays_sha256": {f: arrays_sha256(data / f) for f in (spec.train_file, spec.val_file)},
            "validation": summary["best"],
            "init_from": None if init_from is None else str(init_from),
            **({"labels": ROLLOUT_LABELS if settings.rollouts else
                SCORER_LABELS.format(tol_cm=100 * settings.scorer_tol_m,
                                     tol_deg=math.degrees(settings.scorer_tol_rad))}
               if settings.head_kind == "score_only" else {}),
            **({"successful_poses": "successful rollout start poses of each scene" if settings.rollouts
                else "stand-in: oracle poses jittered +-5 cm / +-5 deg (trained without rollouts)"}
               if settings.head_kind == "n2m" else {}),
            "epochs_run": summary["epochs_run"],
            "train_seconds_total": summary["train_seconds_total"],
        }
        export_fp16(summary["best_path"], art / f"{spec.export_as}.pt", card)
    return summaries


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """``ovmm train placer``: train MoFlo, the disambiguation model and the baselines, export artifacts.

    ``--what`` picks runs: ``moflo`` (MoFlo on the five main tasks' corpus), ``moflo_disambig``
    (warm-started from ``moflo`` on the two-drawer corpus), ``regression``, ``velocity_flow``,
    ``score_only`` (the BCE scorer on rollout outcomes) and ``n2m`` (one per task of
    :data:`N2M_TASKS`, on successful rollout poses). ``--rollouts`` (default: every ``*.jsonl`` in
    ``runs/rollouts``) supplies ``w`` and those labels. ``--reflow`` straightens ``moflo`` and
    ``moflo_disambig`` after training (:meth:`moflo.model.PoseModel.reflow_loss`, run ``<name>_reflow``),
    and the reflowed model is exported under the run's name (``--reflow-rounds``, default 4: reflowed
    again from the last round's result, runs ``<name>_reflow2`` to ``<name>_reflow4``; the per-round
    options default to the shipped recipe, :data:`REFLOW_LR`). Runs live under ``--runs``;
    artifacts go to ``--artifacts`` unless ``--no-export`` (then only the runs' ``best.pt`` are
    written, to be measured before shipping).
    """
    p = argparse.ArgumentParser(prog="moflo.train", description=__doc__.splitlines()[0])
    p.add_argument("--recipe", default=None,
                   help="a training recipe (YAML, moflo.recipe; shipped: artifacts/moflo/recipe.yaml): its "
                   "runs instead of --what and the run flags")
    p.add_argument("--only", nargs="+", default=None, metavar="RUN",
                   help="with --recipe: train only these of its runs (reflow rounds by run name, e.g. "
                   "moflo_reflow4), each from what its init_from left in the runs folder")
    p.add_argument("--data", default="runs/moflo_data")
    p.add_argument("--runs", default="runs/moflo_train")
    p.add_argument("--artifacts", default="artifacts/moflo")
    p.add_argument("--config", default="cpu_small")
    p.add_argument("--pointbert", default="artifacts/moflo/pointbert.pt")
    p.add_argument(
        "--what",
        nargs="+",
        default=["moflo", "moflo_disambig", "regression", "velocity_flow", "score_only", "n2m"],
        choices=["moflo", "moflo_disambig", "regression", "velocity_flow", "score_only", "n2m"],
    )
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--lr", type=float, default=1e-4, help="peak learning rate of main and the baselines")
    p.add_argument("--lr-disambig", type=float, default=1e-4)
    p.add_argument("--epochs-n2m", type=int, default=None, help="default: --epochs-baseline")
    p.add_argument("--no-export", action="store_true")
    p.add_argument("--reflow", action="store_true",
                   help="main/disambig: after training, straighten each on its own couplings (reflow) for "
                   "--epochs-reflow epochs; the reflowed model is the one exported")
    p.add_argument("--epochs-reflow", type=int, nargs="+", default=None,
                   help="epochs of each reflow round (one value per round, the last repeats; default: "
                   "the shipped "
                   f"{' '.join(map(str, REFLOW_EPOCHS))})")
    p.add_argument("--batch-reflow", type=int, default=64,
                   help="reflow batch (smaller than training's: more, smaller steps of an exact regression)")
    p.add_argument("--reflow-path-points", type=int, default=16,
                   help="path points per coupling in each reflow step (they share the context's projection)")
    p.add_argument("--reflow-rounds", type=int, default=len(REFLOW_LR),
                   help="reflow rounds; each after the first starts from, and is anchored to, the last")
    p.add_argument("--lr-reflow", type=float, nargs="+", default=None,
                   help="peak lr of each reflow round (to lr/100, no weight decay: it regresses onto exact "
                   "targets; one value per round, the last repeats; default: the shipped "
                   f"{' '.join(map(str, REFLOW_LR))})")
    p.add_argument("--reflow-anchor-weight", type=float, nargs="+", default=None,
                   help="weight of reflow's anchor term in each round (TrainSettings.reflow_anchor_weight; "
                   "one value per round, the last repeats; default: the shipped "
                   f"{' '.join(map(str, REFLOW_ANCHOR_WEIGHT))})")
    p.add_argument("--reflow-ema", type=float, nargs="+", default=None,
                   help="weight-average decay of each reflow round (TrainSettings.ema_decay, 0: none; one "
                   "value per round, the last repeats; default: the shipped "
                   f"{' '.join(map(str, REFLOW_EMA))})")
    p.add_argument("--source-noise-m", type=float, default=None,
                   help="override the config's head.source_noise_m (training-only source noise)")
    p.add_argument("--source-noise-rad", type=float, default=None,
                   help="override the config's head.source_noise_rad")
    p.add_argument("--tasks-n2m", nargs="+", default=None, help="subset of the n2m tasks")
    p.add_argument("--rollouts", nargs="+", default=list(DEFAULT_ROLLOUTS),
                   help="rollout files or folders of them (ovmm data rollouts): w, N2M's successes, "
                   "the scorer's labels")
    p.add_argument("--no-rollouts", action="store_true",
                   help="train without rollouts: corpus weights, N2M on jittered oracle poses, "
                   "oracle-proximity scorer labels")
    p.add_argument("--epochs-disambig", type=int, default=40)
    p.add_argument("--epochs-baseline", type=int, default=20)
    p.add_argument("--no-resume", action="store_true")
    p.add_argument("--warm-start", default=None,
                   help="runs folder of an earlier training: each run starts from its <name>/best.pt there "
                   "(disambig still starts from this training's main)")
    args = p.parse_args(argv)
    if args.only and not args.recipe:
        p.error("--only picks runs of a --recipe; with flags, pick them with --what")
    if args.reflow_rounds < 1:
        p.error(f"--reflow-rounds must be at least 1, got {args.reflow_rounds}")
    per_round_options = (("--epochs-reflow", "epochs_reflow", REFLOW_EPOCHS),
                         ("--lr-reflow", "lr_reflow", REFLOW_LR), ("--reflow-ema", "reflow_ema", REFLOW_EMA),
                         ("--reflow-anchor-weight", "reflow_anchor_weight", REFLOW_ANCHOR_WEIGHT))
    for flag, dest, shipped in per_round_options:
        values = getattr(args, dest)
        if values is None:  # the shipped recipe, as far as the rounds asked for go
            setattr(args, dest, list(shipped[: args.reflow_rounds]))
        elif len(values) > args.reflow_rounds:
            p.error(f"{flag} gives {len(values)} values for {args.reflow_rounds} reflow rounds "
                    f"(--reflow-rounds); give at most one per round")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run ``ovmm train placer``: the recipe of ``--recipe``, or the one its flags describe."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # progress lines
    args = parse_args(argv)
    torch.set_num_threads(1)
    command = " ".join(["python -m moflo.train", *(argv if argv is not None else sys.argv[1:])])
    if args.recipe:
        recipe = load_recipe(args.recipe)
    else:
        recipe = recipe_from_args(args)
    try:
        execute(recipe, command, resume=not args.no_resume, export=not args.no_export,
                warm_start=args.warm_start, log=log.info, only=args.only)
    except RecipeError as err:
        raise SystemExit(f"{args.recipe}: {err}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
