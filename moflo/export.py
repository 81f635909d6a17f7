"""Shipping a trained pose model: a float16 copy of its checkpoint and the JSON card beside it."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from moflo.model import CHECKPOINT_FORMAT
from ovmm.files import file_sha256
from ovmm.safe_load import load_weights_only


def jsonable(d: dict) -> dict:
    """``d`` as JSON gives it back (tuples become lists): how settings are stored and compared."""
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
