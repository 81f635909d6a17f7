"""Validation of a pose model on a :class:`~moflo.batches.TokenSet`: loss, end-pose errors, score."""

from __future__ import annotations

import numpy as np
import torch

from moflo.batches import TokenSet, pose_errors, rollout_batch, scorer_batch
from moflo.model import PoseModel
from moflo.train_settings import TrainSettings

#: Weight of the 1- vs 10-step gap (cm) in a reflow run's selection score, beside position (cm) and
#: heading (deg) errors: large enough that validation noise in position does not outvote the
#: gap's progress (``docs/experiments.md``).
REFLOW_GAP_WEIGHT = 10.0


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
