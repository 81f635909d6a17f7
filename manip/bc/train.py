"""Training the bc-transformer on scripted demonstrations (negative GMM log-likelihood).

Every position of a window is supervised (the transformer is causal, so position ``k`` predicts
from the ``k + 1`` frames up to it); padded positions before a demo's start carry no loss. One
epoch is ``steps_per_epoch`` AdamW steps on random training windows, followed by the mean NLL on a
fixed set of validation windows. After every epoch ``last.pt`` is written and a line appended to
``train_log.jsonl``; a call on a folder that holds ``last.pt`` resumes from it (the batches of
epoch ``e`` are seeded by ``(seed, e)``, so a resumed run draws what an uninterrupted one would).
At the end ``policy.pt`` (weights, config, statistics; no optimizer state) is written.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch

from manip.bc.checkpoint import mismatch_message, read_checkpoint, save_checkpoint
from manip.bc.config import BCConfig, get_config
from manip.bc.data import DemoWindows, Normaliser
from manip.bc.model import BCTransformer
from ovmm.files import file_sha256

log = logging.getLogger(__name__)

#: Validation windows scored after each epoch (a fixed, evenly spread subset).
VALID_WINDOWS = 2048


def window_nll(model: BCTransformer, batch: dict[str, np.ndarray]) -> torch.Tensor:
    """Mean negative log-likelihood over the unpadded positions of a batch of windows."""
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
    logp = model.log_prob(t["obs"], t["lang"], t["actions"])
    mask = t["mask"].float()
    return -(logp * mask).sum() / mask.sum()


def _lr_lambda(cfg: BCConfig):
    total = cfg.epochs * cfg.steps_per_epoch

    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        progress = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress))

    return f


def train_policy(config: BCConfig | str | Path, demos_path, out_dir, progress: bool = True,
                 encode=None) -> dict:
    """Train (or resume training) a bc-transformer; returns the summary also written to ``summary.json``.

    Args:
        config: a :class:`BCConfig`, a config name (:data:`manip.bc.config.CONFIGS`) or a YAML file.
        demos_path: demo HDF5 file (:func:`manip.demos.generate_demos`).
        out_dir: folder for ``train_log.jsonl``, ``last.pt``, ``policy.pt`` and ``summary.json``.
        progress: print one line per epoch.
        encode: sentence encoder ``list[str] -> (n, 384)``; the shared MiniLM when omitted.

    Raises:
        ValueError: ``out_dir`` holds a checkpoint of another model config or other demos.
    """
    # On two cores torch's default intra-op threading makes LayerNorm backward very slow.
    torch.set_num_threads(1)
    cfg = get_config(config)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sha = file_sha256(demos_path)
    last = out_dir / "last.pt"
    resume = None
    if last.is_file():
        resume = read_checkpoint(last)
        message = mismatch_message(last, cfg, BCConfig.from_dict(resume["config"]))
        if message:
            raise ValueError(f"cannot resume: {message}; use another out_dir")
        if resume["data_sha256"] != sha:
            raise ValueError(f"cannot resume: {last} was trained on demos with sha256 "
                             f"{resume['data_sha256'][:12]}..., {demos_path} has {sha[:12]}...")
    data = DemoWindows(demos_path, cfg, Normaliser.from_dict(resume["normaliser"]) if resume else None,
                       encode=encode)
    torch.manual_seed(cfg.seed)
    model = BCTransformer(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg))
    start_epoch = 0
    if resume:
        model.load_state_dict(resume["model"])
        opt.load_state_dict(resume["optimizer"])
        sched.load_state_dict(resume["scheduler"])
        start_epoch = int(resume["epoch"])
    valid = data.valid_frames[np.linspace(0, len(data.valid_frames) - 1,
                                          min(VALID_WINDOWS, len(data.valid_frames))).astype(int)] \
        if len(data.valid_frames) else data.valid_frames
    valid_batch = data.windows(valid, np.random.default_rng(cfg.seed)) if len(valid) else None
    log_path = out_dir / "train_log.jsonl"
    n_params = sum(p.numel() for p in model.parameters())
    t_run = time.time()
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.time()
        rng = np.random.default_rng([cfg.seed, epoch])
        torch.manual_seed(cfg.seed * 100_003 + epoch)
        model.train()
        losses = []
        for _ in range(cfg.steps_per_epoch):
            frames = rng.choice(data.train_frames, cfg.batch_size)
            loss = window_nll(model, data.windows(frames, rng))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            losses.append(loss.item())
        model.eval()
        with torch.no_grad():
            valid_loss = window_nll(model, valid_batch).item() if valid_batch is not None else None
        row = {"epoch": epoch + 1, "train_nll": float(np.mean(losses)), "valid_nll": valid_loss,
               "lr": sched.get_last_lr()[0], "epoch_s": round(time.time() - t0, 2)}
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        save_checkpoint(last, model, data.normaliser, epoch + 1, sha, optimizer=opt.state_dict(),
                        scheduler=sched.state_dict())
        if progress:
            log.info(json.dumps(row))
    save_checkpoint(out_dir / "policy.pt", model, data.normaliser, cfg.epochs, sha)
    rows = [json.loads(line) for line in log_path.read_text().splitlines()]
    summary = {"config": cfg.to_dict(), "demos": str(demos_path), "data_sha256": sha,
               "num_demos": data.num_demos, "demos_per_task": data.tasks,
               "train_frames": len(data.train_frames), "valid_frames": len(data.valid_frames),
               "parameters": n_params, "epochs": cfg.epochs, "resumed_from_epoch": start_epoch,
               "this_call_s": round(time.time() - t_run, 1),
               "train_s": round(sum(r["epoch_s"] for r in rows), 1),
               "final_train_nll": rows[-1]["train_nll"] if rows else None,
               "final_valid_nll": rows[-1]["valid_nll"] if rows else None}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary

