"""Training of MoFlo and its baselines on cached tokens, with per-epoch checkpoints, resume and selection.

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
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from moflo.config import LEGACY_HEAD_KINDS, MoFloConfig, config_diff, get_config
from moflo.corpus import PlacementData, join_rollout_weights
from moflo.data import DISAMBIG_TASK, MAIN_TASKS
from moflo.model import CHECKPOINT_FORMAT, ObservationTokens, PoseModel, load_pose_model
from moflo.outcomes import RolloutPools, pool_arrays, tuple_keys
from moflo.pose import encode_relative
from moflo.recipe import Recipe, ReflowRecipe, RunRecipe, load_recipe, plan
from moflo.text import make_text_encoder
from moflo.tokens import load_token_cache, observation_centres, token_cache_path
from ovmm.files import file_sha256
from ovmm.safe_load import load_weights_only

SCORER_LABELS = ("oracle proximity, NOT policy success (trained without rollouts): 1 when a candidate is "
                 "within {tol_cm:.0f} cm and {tol_deg:.0f} deg of the task's oracle pose, else 0")
ROLLOUT_LABELS = "policy success: the fixed bc-transformer's outcome from each rollout start pose"


#: Config fields that only shape training (the weights mean the same with any value), so a
#: warm start may change them.
TRAINING_ONLY_FIELDS = ("head.source_noise_m", "head.source_noise_rad", "head.flow_time_zero_share",
                        "head.flow_time_beta")


@dataclass(frozen=True)
class TrainSettings:
    """One training run.

    Attributes:
        head_kind: Head kind of :data:`moflo.config.HEAD_KINDS`.
        use_language: Condition on the instruction (False for N2M).
        epochs: Epochs.
        batch: Batch size.
        lr: Peak learning rate.
        lr_min: Learning rate at the end of the cosine.
        weight_decay: AdamW weight decay.
        grad_clip: Gradient-norm clip.
        seed: Seed of the initialisation, the shuffles and the flow times.
        tasks: Keep only these tasks' tuples (None: all).
        one_per_observation: Keep one tuple per (observation, target) (an instruction-agnostic head
            gains nothing from the paraphrases of one view, but keeps every target a view has).
        x1_jitter_m: Half side of the uniform jitter of ``x1`` in its own frame (N2M's stand-in
            for successful rollout poses); 0 for none.
        x1_jitter_rad: Half range of the heading jitter of ``x1``.
        val_steps: Euler steps of the validation prediction (flow heads).
        scorer_candidates: Layout-aware sampler candidates drawn per tuple (scorer only).
        scorer_tol_m: Position tolerance of the scorer's oracle-proximity label.
        scorer_tol_rad: Heading tolerance of the scorer's oracle-proximity label.
        reflow: Train by :meth:`moflo.model.PoseModel.reflow_loss` on the frozen warm-start
            model's own couplings instead of the flow loss (``moflo`` only; needs ``init_from``).
        reflow_path_points: Path points per coupling in each reflow step (besides the t = 0
            anchor); they share the context's projection, so more cost little.
        reflow_anchor_weight: Weight of reflow's anchor term (``anchor_weight`` of
            :meth:`moflo.model.PoseModel.reflow_loss`).
        rollouts: Rollout files (``ovmm data rollouts``): ``w`` from the policy's outcome at each
            tuple's target, N2M's successful poses, the scorer's labels. Empty: none (stand-ins).
        ema_decay: Decay of an exponential moving average of the trained weights, updated every
            step (warming up as ``min(decay, (1 + step) / (10 + step))``); 0 for none. With one,
            validation, selection, ``best.pt`` and so the export are the average's. Why: at a
            reflow lr that straightens fast (measured from the main model's second round, a
            constant 2e-4 took the validation gap from 0.31 to 0.135 cm in 23 epochs, where 5e-5
            took 28 epochs to 0.23), the raw weights move the 1-step prediction 2.5-4 cm from the
            teacher's and the validation position error by up to +-0.6 cm from one measurement
            to the next; the average's 1-step prediction moved 2 cm, its position error went
            smoothly from 20.6 to 20.2 cm, and its gap fell as fast.
    """

    head_kind: str = "moflo"
    use_language: bool = True
    epochs: int = 40
    batch: int = 128
    lr: float = 1e-4
    lr_min: float = 1e-6
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 42
    tasks: tuple[str, ...] | None = None
    one_per_observation: bool = False
    x1_jitter_m: float = 0.0
    x1_jitter_rad: float = 0.0
    val_steps: int = 1
    scorer_candidates: int = 32
    scorer_tol_m: float = 0.10
    scorer_tol_rad: float = math.radians(10.0)
    reflow: bool = False
    reflow_path_points: int = 1
    rollouts: tuple[str, ...] = ()
    ema_decay: float = 0.0
    reflow_anchor_weight: float = 1.0

    def __post_init__(self):
        """Read an earlier head-kind name (``x1_flow``, ``gmm``, ``scorer``: older cards) as today's."""
        object.__setattr__(self, "head_kind", LEGACY_HEAD_KINDS.get(self.head_kind, self.head_kind))


@dataclass
class TokenSet:
    """A corpus's tuples as tensors, with its cached tokens.

    ``visual`` is per observation and ``text`` / ``text_mask`` per paraphrase; ``obs`` / ``text_idx``
    index them per tuple. Poses are encoded relative to each tuple's capture pose
    (:mod:`moflo.pose`); ``scale_m`` converts encoded position units to metres. ``candidates``
    (n, C, 4), scorer only, are the tuple's layout-aware sampler candidates in the same encoding.
    ``pool`` (n, P, 4) with ``pool_success`` / ``pool_valid`` (n, P), with rollouts only, are the
    rollout start poses of each tuple's scene (N2M: the successful ones), in the same encoding.
    """

    visual: torch.Tensor
    text: torch.Tensor
    text_mask: torch.Tensor
    obs: torch.Tensor
    text_idx: torch.Tensor
    x0: torch.Tensor
    x1: torch.Tensor
    weight: torch.Tensor
    scale_m: float
    task: np.ndarray
    candidates: torch.Tensor | None = None
    centres: torch.Tensor | None = None
    pool: torch.Tensor | None = None
    pool_success: torch.Tensor | None = None
    pool_valid: torch.Tensor | None = None
    weights_info: dict | None = None

    def __len__(self) -> int:
        return len(self.obs)

    def tokens(self, idx: torch.Tensor, use_language: bool) -> ObservationTokens:
        """Conditioning of tuples ``idx`` (float32)."""
        obs = self.obs[idx]
        vis = self.visual[obs].float()
        centres = None if self.centres is None else self.centres[obs]
        if not use_language:
            return ObservationTokens(visual=vis, centres=centres)
        t = self.text_idx[idx]
        return ObservationTokens(visual=vis, text=self.text[t].float(), text_mask=self.text_mask[t],
                                 centres=centres)


def load_token_set(
    corpus_path: str | Path, model: PoseModel, settings: TrainSettings, cache_path: str | Path | None = None,
    pools: RolloutPools | None = None,
) -> TokenSet:
    """A corpus's tuples with the tokens of ``model``'s frozen Point-BERT (the cache is built if missing).

    ``pools`` are the already loaded ``settings.rollouts`` (loaded here when None).
    """
    from moflo.tokens import build_token_cache

    data = PlacementData.load(corpus_path)
    cache_path = Path(cache_path) if cache_path else token_cache_path(corpus_path, model.visual)
    if not cache_path.is_file():
        build_token_cache(data, model.visual, make_text_encoder(model.config.text), cache_path)
    cache = load_token_cache(cache_path, data, model.visual)
    a = data.arrays
    keep = np.ones(len(data), dtype=bool)
    task = a["obs_task"][a["tuple_obs"]]
    weights_info = None
    if not settings.rollouts:
        pools = None
    else:
        pools = pools or RolloutPools.load(settings.rollouts)
        a, weights_info = join_rollout_weights(a, pools.oracle, "rollouts: " + ", ".join(pools.sources))
        weights_info["failure_weighted_tuples"] = int((a["tuple_weight"] < 1).sum())
    if settings.tasks is not None:
        keep &= np.isin(task, settings.tasks)
    if settings.one_per_observation:
        first = np.zeros(len(data), dtype=bool)
        pairs = np.char.add(a["tuple_obs"].astype(str), np.char.add("/", a["tuple_target"]))
        first[np.unique(pairs, return_index=True)[1]] = True
        keep &= first
    pool_heads = ("n2m", "score_only")
    if pools is not None and settings.head_kind in pool_heads:
        keys = tuple_keys(a, np.arange(len(data)))
        world, success, valid = pool_arrays(pools, keys, successes_only=settings.head_kind == "n2m")
        keep &= valid.any(1)  # a scene without (successful) rollouts teaches these heads nothing
    scale_m = model.config.head.pose_scale_m
    x0, x1 = data.encoded_poses(scale_m)
    sel = np.flatnonzero(keep)
    pool = None
    if pools is not None and settings.head_kind in pool_heads:
        n, width = len(sel), world.shape[1]
        x0w = np.repeat(a["obs_x0_xyh"][a["tuple_obs"][sel]], width, axis=0)  # each row's x0, per entry
        pool = encode_relative(x0w, world[sel].reshape(-1, 3), scale_m).reshape(n, width, 4)
        success, valid = success[sel], valid[sel]
    candidates = None
    if settings.head_kind == "score_only":
        candidates = torch.from_numpy(_sampler_candidates(data, sel, settings.scorer_candidates, scale_m,
                                                          settings.seed))
    return TokenSet(
        visual=torch.from_numpy(cache["visual"]),
        text=torch.from_numpy(cache["text"]),
        text_mask=torch.from_numpy(cache["text_mask"]),
        obs=torch.from_numpy(a["tuple_obs"][sel].astype(np.int64)),
        text_idx=torch.from_numpy(a["tuple_text"][sel].astype(np.int64)),
        x0=torch.from_numpy(x0[sel]),
        x1=torch.from_numpy(x1[sel]),
        # N2M's and the scorer's samples carry their own outcome: no w on top
        weight=torch.from_numpy(np.ones(len(sel), np.float32) if pool is not None
                                else np.asarray(a["tuple_weight"])[sel].astype(np.float32)),
        scale_m=scale_m,
        task=task[sel],
        candidates=candidates,
        centres=(torch.from_numpy(observation_centres(data, model.config.visual))
                 if model.config.head.visual_positions else None),
        pool=None if pool is None else torch.from_numpy(pool),
        pool_success=None if pool is None else torch.from_numpy(success),
        pool_valid=None if pool is None else torch.from_numpy(valid),
        weights_info=weights_info,
    )


def _sampler_candidates(
    data: PlacementData, sel: np.ndarray, n: int, scale_m: float, seed: int
) -> np.ndarray:
    """(len(sel), n, 4) layout-aware candidates per tuple, encoded relative to its capture pose."""
    from ovmm.world.env import ROBOT_FOOTPRINT
    from ovmm.world.kitchen import build_kitchen
    from ovmm.world.sampler import layout_aware_candidates

    a = data.arrays
    rng = np.random.default_rng(seed)
    pools: dict[tuple[int, int, str], np.ndarray] = {}
    out = np.zeros((len(sel), n, 4), np.float32)
    for row, i in enumerate(sel):
        obs = a["tuple_obs"][i]
        key = (int(a["obs_layout"][obs]), int(a["obs_style"][obs]), str(a["tuple_target"][i]))
        if key not in pools:
            kitchen = build_kitchen(key[0], key[1])
            pools[key] = layout_aware_candidates(kitchen.fixture(key[2]), kitchen.occupancy, ROBOT_FOOTPRINT,
                                                 rng, 8 * n)
        pool = pools[key]
        pick = pool[rng.choice(len(pool), n, replace=len(pool) < n)]
        out[row] = encode_relative(a["obs_x0_xyh"][obs], pick, scale_m)
    return out


def scorer_batch(data: TokenSet, idx: torch.Tensor, settings: TrainSettings,
                 generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(candidates (B, 4), oracle-proximity labels (B,)) for scorer training rows ``idx``.

    Half the rows take one of the tuple's sampler candidates, half a pose jittered within twice the
    label tolerance around the oracle (so the boundary is seen from both sides); the label is 1 when
    the pose is within the tolerance of the oracle.
    """
    x1 = data.x1[idx]
    b = len(idx)
    near = jitter_x1(x1, data.scale_m, 2 * settings.scorer_tol_m, 2 * settings.scorer_tol_rad, generator)
    k = torch.randint(data.candidates.shape[1], (b,), generator=generator)
    far = data.candidates[idx, k]
    cand = torch.where((torch.rand(b, generator=generator) < 0.5)[:, None], near, far)
    return cand, proximity_labels(cand, x1, data.scale_m, settings)


def rollout_batch(data: TokenSet, idx: torch.Tensor, settings: TrainSettings,
                  generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(poses (B, 4), success labels (B,)): one rollout start pose of each row's scene.

    N2M (successes only in its pool) draws uniformly; the scorer draws a success or a failure
    half and half, falling back to whatever its scene has.
    """
    valid = data.pool_valid[idx]
    success = data.pool_success[idx] & valid
    if settings.head_kind == "score_only":
        want = (torch.rand(len(idx), generator=generator) < 0.5)[:, None]
        mask = torch.where(want, success, valid & ~success)
        mask = torch.where(mask.any(1, keepdim=True), mask, valid)
    else:
        mask = valid
    k = torch.multinomial(mask.float(), 1, generator=generator)[:, 0]
    return data.pool[idx, k], data.pool_success[idx, k].float()


def proximity_labels(
    cand: torch.Tensor, x1: torch.Tensor, scale_m: float, settings: TrainSettings
) -> torch.Tensor:
    """1.0 where encoded poses lie within the label tolerance of the oracle ``x1``, else 0.0."""
    pos_cm, head_deg = pose_errors(cand, x1, scale_m)
    ok = (pos_cm <= 100 * settings.scorer_tol_m) & (head_deg <= math.degrees(settings.scorer_tol_rad))
    return torch.from_numpy(ok.astype(np.float32))


def jitter_x1(
    x1: torch.Tensor,
    scale_m: float,
    jitter_m: float,
    jitter_rad: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """Uniform jitter of encoded poses: +-``jitter_m`` in each pose's own frame, +-``jitter_rad`` heading."""
    n = x1.shape[0]
    u = (torch.rand(n, 3, generator=generator) * 2 - 1) * torch.tensor([jitter_m, jitter_m, jitter_rad])
    h = torch.atan2(x1[:, 3], x1[:, 2])
    c, s = torch.cos(h), torch.sin(h)
    dxy = torch.stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1]], -1) / scale_m
    h2 = h + u[:, 2]
    return torch.cat([x1[:, :2] + dxy, torch.cos(h2)[:, None], torch.sin(h2)[:, None]], -1)


def pose_errors(pred: torch.Tensor, target: torch.Tensor, scale_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-row (position error cm, heading error deg) between poses encoded in one frame.

    The encoding is a rotation and a scaling away from the world, so distances carry over.
    """
    pos_m = ((pred[:, :2] - target[:, :2]) * scale_m).norm(dim=-1)
    dh = torch.atan2(pred[:, 3], pred[:, 2]) - torch.atan2(target[:, 3], target[:, 2])
    dh = torch.remainder(dh + math.pi, 2 * math.pi) - math.pi
    return (100 * pos_m).numpy(), np.degrees(dh.abs().numpy())


@torch.no_grad()
def validate(model: PoseModel, data: TokenSet, settings: TrainSettings, batch: int = 512) -> dict:
    """Validation loss, end-pose errors and the selection score (lower is better)."""
    model.eval()
    gen = torch.Generator().manual_seed(settings.seed)
    losses, pos, head, gap = [], [], [], []
    use_lang = model.config.head.use_language
    for i in range(0, len(data), batch):
        idx = torch.arange(i, min(i + batch, len(data)))
        tokens = data.tokens(idx, use_lang)
        x0, x1 = data.x0[idx], data.x1[idx]
        if model.kind == "score_only":
            cand, label = (rollout_batch if data.pool is not None else scorer_batch)(data, idx, settings, gen)
            losses.append(float(model.loss(tokens, x0, cand, data.weight[idx], label=label)) * len(idx))
        elif data.pool is not None:  # N2M: the NLL of successful rollout poses
            succ, _ = rollout_batch(data, idx, settings, gen)
            losses.append(float(model.loss(tokens, x0, succ, data.weight[idx], generator=gen)) * len(idx))
        else:
            losses.append(float(model.loss(tokens, x0, x1, data.weight[idx], generator=gen)) * len(idx))
        if model.kind == "score_only":  # the pick among the tuple's sampler candidates
            pool = data.candidates[idx]
            pred = pool[torch.arange(len(idx)), model.score(tokens, x0, pool).argmax(-1)]
        elif model.kind == "n2m":
            logits, means, _ = model.gmm_params(x0, model.context(tokens))
            pred = means[torch.arange(len(idx)), logits.argmax(-1)]
        else:
            pred = model.predict(tokens, x0, settings.val_steps)
            if model.kind == "moflo":  # how straight the learnt flow is: 1 vs 10 Euler steps
                one = pred if settings.val_steps == 1 else model.predict(tokens, x0, 1)
                gap.append(pose_errors(one, model.predict(tokens, x0, 10), data.scale_m)[0])
        p, h = pose_errors(pred, x1, data.scale_m)
        pos.append(p)
        head.append(h)
    model.train()
    pos_cm, head_deg = np.concatenate(pos), np.concatenate(head)
    out = {
        "val_loss": sum(losses) / len(data),
        "val_position_cm": float(pos_cm.mean()),
        "val_heading_deg": float(head_deg.mean()),
        **({"val_euler_1_vs_10_cm": float(np.concatenate(gap).mean())} if gap else {}),
    }
    out["score"] = out["val_loss"] if model.kind == "n2m" else out["val_position_cm"] + out["val_heading_deg"]
    if settings.reflow:  # a straightening run is chosen on straightness too
        out["score"] += REFLOW_GAP_WEIGHT * out["val_euler_1_vs_10_cm"]
    return out


#: Weight of the 1- vs 10-step gap (cm) in a reflow run's selection score, beside position (cm) and
#: heading (deg) errors. Why: at 1, validation position noise of 0.02 cm outweighed the gap's
#: progress; measured, the main model's fourth round kept epoch 12 (gap 0.081 cm) over its last,
#: epoch 39 (gap 0.069 cm, position 0.02 cm worse).
REFLOW_GAP_WEIGHT = 10.0


def _teacher_targets(teacher: PoseModel, data: TokenSet, use_language: bool,
                     batch: int = 512) -> torch.Tensor:
    """(n, 4) frozen ``teacher``'s t = 0 predictions for every tuple of ``data`` (reflow's ``f0``)."""
    out = []
    for i in range(0, len(data), batch):
        idx = torch.arange(i, min(i + batch, len(data)))
        out.append(teacher.teacher_targets(data.tokens(idx, use_language), data.x0[idx]))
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
        teacher_f0 = _teacher_targets(load_pose_model(init_from).eval(), train_set, settings.use_language)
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
        defaults = _jsonable(asdict(TrainSettings()))
        saved = {**{k: v for k, v in defaults.items() if k not in state["settings"]}, **state["settings"]}
        if saved != _jsonable(asdict(settings)):
            raise ValueError(f"{last} was written with other settings; pass resume=False or another out_dir")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        start_epoch, best = state["epoch"] + 1, state["best"]
        log(f"resumed from {last} at epoch {start_epoch}")
    meta_base = {
        "settings": _jsonable(asdict(settings)),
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
                loss = model.reflow_loss(train_set.tokens(idx, use_lang), train_set.x0[idx], teacher_f0[idx],
                                         train_set.weight[idx], gen, settings.reflow_path_points,
                                         settings.reflow_anchor_weight)
            else:
                loss = model.loss(train_set.tokens(idx, use_lang), train_set.x0[idx], x1,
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
                "settings": _jsonable(asdict(settings)),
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


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d))


def export_fp16(checkpoint: str | Path, out_path: str | Path, card: dict) -> dict:
    """Re-save a pose-model checkpoint with float16 weights (loading casts back) and write its JSON card."""
    raw = load_weights_only(checkpoint)
    if raw.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{checkpoint} is not a pose-model checkpoint")
    raw["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in raw["state_dict"].items()}
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(raw, out_path)
    card = {
        "artifact": out_path.name,
        "dtype": "float16",
        "config": raw["config"],
        **card,
        "training": raw["meta"],
        "sha256": file_sha256(out_path),
    }
    out_path.with_suffix(".json").write_text(json.dumps(card, indent=2))
    return card


# -- command line ---------------------------------------------------------------------------------

N2M_TASKS = (*MAIN_TASKS, DISAMBIG_TASK)
#: The shipped reflow recipe, per round (``--lr-reflow``, ``--reflow-ema``, ``--epochs-reflow``,
#: ``--reflow-anchor-weight``): two rounds at a low lr without a weight average, then two at four
#: times the lr with an average and a lighter anchor, which straighten several times faster
#: (measured in pilots from the second round, :attr:`TrainSettings.ema_decay`).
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
    if "main" in args.what:
        runs.append(RunRecipe(name="main", train="main_train.npz", val="main_val.npz", settings=common,
                              reflow=reflow))
    if "disambig" in args.what:
        runs.append(RunRecipe(name="disambig", train="disambig_train.npz", val="disambig_val.npz",
                              init_from="main", reflow=reflow,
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


def execute(recipe: Recipe, command: str, resume: bool = True, export: bool = True,
            warm_start: str | Path | None = None, log=print) -> list[dict]:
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

    Returns:
        The summaries of :func:`train`, in order.
    """
    data, runs, art = Path(recipe.data), Path(recipe.runs_dir), Path(recipe.artifacts)
    config = get_config(recipe.config)
    noise = {k: v for k, v in (("source_noise_m", recipe.source_noise_m),
                               ("source_noise_rad", recipe.source_noise_rad)) if v is not None}
    if noise:
        config = replace(config, head=replace(config.head, **noise))
    # Every run's rollout files are resolved before the first trains: a missing one stops it at once.
    specs = [replace(spec, settings=replace(spec.settings, rollouts=rollout_files(spec.settings.rollouts)))
             for spec in plan(recipe)]
    summaries = []
    for spec in specs:
        settings = spec.settings
        init_from = None if spec.init_from is None else runs / spec.init_from / "best.pt"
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

    ``--what`` picks runs: ``main`` (MoFlo on the five tasks), ``disambig`` (warm-started from
    ``main`` on the two-drawer corpus, lr ``--lr`` to 1e-5), ``regression``, ``velocity_flow``,
    ``score_only`` (the BCE scorer on rollout outcomes) and ``n2m`` (one per task of
    :data:`N2M_TASKS`, on successful rollout poses). ``--rollouts`` (default: every ``*.jsonl`` in
    ``runs/rollouts``) supplies ``w`` and those labels. ``--reflow`` straightens ``main`` and
    ``disambig`` after training (:meth:`moflo.model.PoseModel.reflow_loss`, run ``<name>_reflow``),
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
    p.add_argument("--data", default="runs/moflo_data")
    p.add_argument("--runs", default="runs/moflo_train")
    p.add_argument("--artifacts", default="artifacts/moflo")
    p.add_argument("--config", default="cpu_small")
    p.add_argument("--pointbert", default="artifacts/moflo/pointbert.pt")
    p.add_argument(
        "--what",
        nargs="+",
        default=["main", "disambig", "regression", "velocity_flow", "score_only", "n2m"],
        choices=["main", "disambig", "regression", "velocity_flow", "score_only", "n2m"],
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
    args = parse_args(argv)
    torch.set_num_threads(1)
    command = " ".join(["python -m moflo.train", *(argv if argv is not None else sys.argv[1:])])
    if args.recipe:
        recipe = load_recipe(args.recipe)
    else:
        recipe = recipe_from_args(args)
    execute(recipe, command, resume=not args.no_resume, export=not args.no_export,
            warm_start=args.warm_start, log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
