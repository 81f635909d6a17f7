"""The settings of one pose-model training run (:class:`TrainSettings`), and the label notes cards carry.

A light module (no torch): the recipe (:mod:`moflo.recipe`) validates against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from moflo.config import LEGACY_HEAD_KINDS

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
            validation, selection, ``best.pt`` and so the export are the average's (it steadies
            a fast reflow lr; the pilots: ``docs/experiments.md``).
        random_subset: Each step reads, per tuple, one of its observation's point subsets at
            random (a corpus rendered with ``ovmm data placement --point-subsets K``), so the head
            meets the subset variation a fresh draw brings at run time; with ``reflow`` the
            teacher's targets are its mean over all K subsets, so one subset learns to give
            what K averaged gave. Validation reads subset 0.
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
    random_subset: bool = False

    def __post_init__(self):
        """Read an earlier head-kind name (``x1_flow``, ``gmm``, ``scorer``: older cards) as today's."""
        object.__setattr__(self, "head_kind", LEGACY_HEAD_KINDS.get(self.head_kind, self.head_kind))
