"""bc-transformer checkpoints: weights, config and normalisation statistics in one file.

A checkpoint is a ``torch.save`` dict with ``format``, ``config`` (:meth:`BCConfig.to_dict`),
``normaliser`` (:meth:`Normaliser.to_dict`), ``model`` (state dict), ``epoch`` and ``data_sha256``;
training checkpoints add ``optimizer`` and ``scheduler``. Only tensors and plain Python data are
stored, so every checkpoint loads with ``weights_only=True`` (:func:`read_checkpoint`); a file that
would need unpickling is refused.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from manip.bc.config import BCConfig, get_config
from manip.bc.data import Normaliser
from manip.bc.model import BCTransformer
from ovmm.safe_load import load_weights_only

FORMAT = "ovmm-bc-transformer/1"


def save_checkpoint(path, model: BCTransformer, normaliser: Normaliser, epoch: int, data_sha256: str,
                    **extra) -> None:
    """Write a checkpoint atomically (a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    torch.save({"format": FORMAT, "config": model.cfg.to_dict(), "normaliser": normaliser.to_dict(),
                "model": model.state_dict(), "epoch": epoch, "data_sha256": data_sha256, **extra}, tmp)
    tmp.replace(path)


def mismatch_message(path, expected: BCConfig, found: BCConfig) -> str | None:
    """A message naming the model fields on which a checkpoint's config differs, or None."""
    diff = expected.model_differences(found)
    if not diff:
        return None
    fields = "; ".join(f"{k}: expected {a!r}, checkpoint has {b!r}" for k, (a, b) in diff.items())
    return (f"checkpoint {path} was trained with config {found.name!r}, which does not match config "
            f"{expected.name!r} on {sorted(diff)} ({fields})")


def read_checkpoint(path) -> dict:
    """The raw dict of a bc-transformer checkpoint (final or resume), read without unpickling.

    Raises:
        FileNotFoundError: no such file.
        ovmm.safe_load.UnsafeCheckpointError: the file holds pickled objects (a ValueError whose
            message says how to convert a trusted file).
        ValueError: not a bc-transformer checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no bc-transformer checkpoint at {path}")
    ckpt = load_weights_only(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path} is not a bc-transformer checkpoint (format {FORMAT!r})")
    return ckpt


def load_checkpoint(path, expect: BCConfig | str | None = None) -> tuple[BCTransformer, Normaliser, dict]:
    """Load a checkpoint into an eval-mode model.

    Args:
        path: checkpoint file.
        expect: a config (or its name) the checkpoint must match on the model fields.

    Returns:
        The model, its normaliser and the raw checkpoint dict.

    Raises:
        FileNotFoundError: no such file.
        ovmm.safe_load.UnsafeCheckpointError: the file would need unpickling, which can run
            arbitrary code (the message says how to convert a trusted file).
        ValueError: not a bc-transformer checkpoint, or its config differs from ``expect`` (the
            message names the differing fields).
    """
    ckpt = read_checkpoint(path)
    cfg = BCConfig.from_dict(ckpt["config"])
    if expect is not None:
        message = mismatch_message(path, get_config(expect), cfg)
        if message:
            raise ValueError(message)
    model = BCTransformer(cfg)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, Normaliser.from_dict(ckpt["normaliser"]), ckpt
