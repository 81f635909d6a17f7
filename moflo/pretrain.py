"""Masked-point pretraining of the project's Point-BERT on its own rendered ego clouds, then frozen.

No official Point-BERT weights are reachable offline, so the visual tower is pretrained here with
:class:`~moflo.pointbert.MaskedPointPretrainer` (hide 60 % of the groups, reconstruct their
points, Chamfer loss) on the training corpora's observations only (never the validation or
held-out scenes, whose clouds give the reported held-out Chamfer distance). Each step draws a
batch of clouds and permutes their points, which moves the farthest-point-sampling start and so
varies the grouping. Training stops at a step or wall-time budget, whichever comes first.

The encoder is saved in :mod:`moflo.pointbert`'s checkpoint format (float16 weights to keep the
artifact small; loading casts them back) beside a JSON card.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from moflo.config import get_config
from moflo.corpus import PlacementData
from moflo.pointbert import CHECKPOINT_FORMAT, MaskedPointPretrainer, PointBertEncoder
from ovmm.files import file_sha256

log = logging.getLogger(__name__)


def _clouds(paths: list[str | Path]) -> tuple[np.ndarray, dict[str, str]]:
    arrays = [PlacementData.load(p) for p in paths]
    return (np.concatenate([d.arrays["points"] for d in arrays]), {str(p): file_sha256(p) for p in paths})


@torch.no_grad()
def chamfer_on(pretrainer: MaskedPointPretrainer, clouds: np.ndarray, batch: int, seed: int) -> float:
    """Mean masked-reconstruction Chamfer distance over ``clouds`` (fixed masks from ``seed``)."""
    pretrainer.eval()
    gen = torch.Generator().manual_seed(seed)
    losses = [
        float(pretrainer(torch.from_numpy(clouds[i : i + batch].astype(np.float32)), gen))
        * len(clouds[i : i + batch])
        for i in range(0, len(clouds), batch)
    ]
    pretrainer.train()
    return sum(losses) / max(len(clouds), 1)


def save_pointbert_fp16(encoder: PointBertEncoder, path: str | Path) -> None:
    """Save in :func:`moflo.pointbert.save_pointbert`'s format with float16 floating-point tensors."""
    sd = {k: (v.half() if v.is_floating_point() else v) for k, v in encoder.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "config": asdict(encoder.config), "state_dict": sd}, path)


def pretrain(
    train_paths: list[str | Path],
    eval_paths: list[str | Path],
    out_path: str | Path,
    config_name: str = "cpu_small",
    max_steps: int = 2000,
    max_seconds: float = 240.0,
    batch: int = 16,
    lr: float = 1e-3,
    lr_min: float = 1e-5,
    weight_decay: float = 0.05,
    seed: int = 42,
    command: str = "",
    log=print,
) -> dict:
    """Pretrain, save the encoder to ``out_path`` and its card beside it (``.json``); returns the card."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    config = get_config(config_name)
    train, train_hashes = _clouds(train_paths)
    held, held_hashes = (
        _clouds(eval_paths) if eval_paths else (np.zeros((0,) + train.shape[1:], np.float16), {})
    )
    encoder = PointBertEncoder(config.visual)
    pretrainer = MaskedPointPretrainer(encoder)
    opt = torch.optim.AdamW(pretrainer.parameters(), lr=lr, weight_decay=weight_decay)
    held_before = chamfer_on(pretrainer, held[:128], batch, seed) if len(held) else None
    t0 = time.perf_counter()
    losses: list[float] = []
    step = 0
    while step < max_steps and time.perf_counter() - t0 < max_seconds:
        # Cosine over the step budget; a wall-time stop just ends it early.
        for g in opt.param_groups:
            g["lr"] = lr_min + 0.5 * (lr - lr_min) * (1 + math.cos(math.pi * step / max_steps))
        idx = rng.choice(len(train), batch, replace=False)
        perm = rng.permutation(train.shape[1])
        pts = torch.from_numpy(train[idx][:, perm].astype(np.float32))
        loss = pretrainer(pts)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(pretrainer.parameters(), 1.0)
        opt.step()
        losses.append(float(loss))
        step += 1
        if step % 50 == 0:
            log(f"step {step} loss {np.mean(losses[-50:]):.5f} ({time.perf_counter() - t0:.0f} s)")
    seconds = time.perf_counter() - t0
    held_after = chamfer_on(pretrainer, held[:128], batch, seed) if len(held) else None
    encoder.eval()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    save_pointbert_fp16(encoder, out_path)
    card = {
        "artifact": out_path.name,
        "kind": "pointbert",
        "format": CHECKPOINT_FORMAT,
        "dtype": "float16",
        "command": command,
        "config": config_name,
        "visual_config": asdict(config.visual),
        "objective": "masked point modelling (Point-MAE form): 60 % of groups hidden, Chamfer (squared L2) "
        "on the hidden groups' points in 1/xyz_scale units",
        "train_data_sha256": train_hashes,
        "eval_data_sha256": held_hashes,
        "train_clouds": int(len(train)),
        "eval_clouds": int(min(len(held), 128)),
        "steps": step,
        "batch": batch,
        "lr": [lr, lr_min],
        "seconds": round(seconds, 1),
        "seed": seed,
        "train_loss_first50": float(np.mean(losses[:50])) if losses else None,
        "train_loss_last50": float(np.mean(losses[-50:])) if losses else None,
        "eval_chamfer_before": held_before,
        "eval_chamfer_after": held_after,
        "sha256": file_sha256(out_path),
    }
    out_path.with_suffix(".json").write_text(json.dumps(card, indent=2))
    return card


def main(argv: list[str] | None = None) -> int:
    """``ovmm train pointbert``: pretrain Point-BERT on the rendered corpora."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # progress lines
    p = argparse.ArgumentParser(prog="moflo.pretrain", description=__doc__.splitlines()[0])
    p.add_argument("--data", default="runs/moflo_data")
    p.add_argument("--out", default="artifacts/moflo/pointbert.pt")
    p.add_argument("--config", default="cpu_small")
    p.add_argument("--max-steps", type=int, default=2000)
    p.add_argument("--max-seconds", type=float, default=240.0)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--seed", type=int, default=42)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    d = Path(args.data)
    command = " ".join(["python -m moflo.pretrain", *(argv if argv is not None else sys.argv[1:])])
    card = pretrain(
        [d / "main_train.npz", d / "disambig_train.npz"],
        [d / "main_val.npz", d / "heldout.npz"],
        args.out,
        args.config,
        args.max_steps,
        args.max_seconds,
        args.batch,
        seed=args.seed,
        command=command,
        log=log.info,
    )
    print(json.dumps(card, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
