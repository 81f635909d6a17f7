"""Pose-model checkpoints: the file format, loading with its checks, and the float16 artifact with its card.

A checkpoint (:meth:`moflo.model.PoseModel.save`) holds ``format``, the model's ``config``, the
weights and free-form ``meta`` (the training run). A frozen Point-BERT is referenced by file name
and sha256 (``pointbert``) instead of copied; loading finds it and refuses another encoder. Loads
read tensors and plain data only (:mod:`ovmm.safe_load`), never pickles. As
:mod:`manip.bc.checkpoint` is for the policy.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from moflo.config import MoFloConfig, config_diff

if TYPE_CHECKING:
    from moflo.model import PoseModel

from ovmm.files import file_sha256
from ovmm.safe_load import load_weights_only

CHECKPOINT_FORMAT = "moflo-pose-model/2"
_OLD_FORMATS = {
    "moflo-pose-model/1": "its poses are encoded in the world frame normalised by each kitchen's floor "
    "bounds, while this code encodes every pose relative to the capture pose x0",
}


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


def resolve_pointbert(ref: dict, checkpoint_path: Path, pointbert_path: str | Path | None = None) -> Path:
    """The Point-BERT file a checkpoint references, checked by sha256.

    Looks at ``pointbert_path`` when given, else beside the checkpoint, at the path recorded at
    training time, and in ``artifacts/moflo/``; the first existing file must match the sha256.

    Raises:
        FileNotFoundError: None of those files exists.
        ValueError: The file found has another sha256 (another encoder than the head was trained on).
    """
    from moflo.settings import ARTIFACT_DIR
    from ovmm.files import file_sha256

    if pointbert_path is not None:
        candidates = [Path(pointbert_path)]
    else:
        candidates = [checkpoint_path.parent / ref["file"], Path(ref["path"]), ARTIFACT_DIR / ref["file"]]
    for cand in candidates:
        if cand.is_file():
            sha = file_sha256(cand)
            if sha != ref["sha256"]:
                raise ValueError(
                    f"checkpoint {checkpoint_path} was trained on the Point-BERT with sha256 "
                    f"{ref['sha256']}, "
                    f"but {cand} has sha256 {sha}: its tokens would not be the ones the head learned; "
                    "restore that encoder file or retrain the head")
            return cand
    raise FileNotFoundError(f"checkpoint {checkpoint_path} references Point-BERT {ref['file']!r} "
                            f"(sha256 {ref['sha256']}), found at none of {[str(c) for c in candidates]}")


def load_pose_model(path: str | Path, expected: MoFloConfig | None = None,
                    expected_kind: str | None = None, device: str = "cpu",
                    pointbert_path: str | Path | None = None) -> PoseModel:
    """Load a :meth:`PoseModel.save` checkpoint, in eval mode.

    Args:
        path: Checkpoint file.
        expected: If given, the checkpoint's config must equal it (``name`` aside).
        expected_kind: If given, the head kind the caller needs.
        device: Where to put the model.
        pointbert_path: Where the referenced Point-BERT is, overriding the search of
            :func:`resolve_pointbert`.

    Raises:
        FileNotFoundError: No file at ``path``, or the referenced Point-BERT is nowhere.
        ovmm.safe_load.UnsafeCheckpointError: The file would need unpickling, which can run
            arbitrary code (a ValueError naming the file and how to convert it).
        ValueError: Not a pose-model checkpoint, an old format, a Point-BERT with another sha256,
            or its config differs (the message names every differing field with both values and
            both config names).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no MoFlo checkpoint at {path}")
    raw = load_weights_only(path)
    fmt = raw.get("format") if isinstance(raw, dict) else None
    if fmt in _OLD_FORMATS:
        raise ValueError(f"{path} is a {fmt!r} checkpoint: {_OLD_FORMATS[fmt]} ({CHECKPOINT_FORMAT!r}); "
                         "retrain it with `python -m moflo.train`")
    if fmt != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a MoFlo pose-model checkpoint (format {CHECKPOINT_FORMAT!r})")
    config = MoFloConfig.from_dict(raw["config"])
    if expected is not None:
        diff = config_diff(config, expected)
        if diff:
            lines = "; ".join(f"{k}: {a!r} (checkpoint) vs {b!r} (expected)" for k, (a, b) in diff.items())
            raise ValueError(f"checkpoint {path} holds config {config.name!r}, expected config "
                             f"{expected.name!r}; differing fields: {lines}")
    if expected_kind is not None and config.head.kind != expected_kind:
        raise ValueError(f"checkpoint {path} has a {config.head.kind!r} head; this needs {expected_kind!r}")
    from moflo.model import PoseModel  # the model imports this module for its format

    model = PoseModel(config)
    ref = raw.get("pointbert")
    if ref is None:
        model.load_state_dict(raw["state_dict"])
    else:
        model.attach_pointbert(resolve_pointbert(ref, path, pointbert_path))
        missing, unexpected = model.load_state_dict(raw["state_dict"], strict=False)
        not_visual = [k for k in missing if not k.startswith("visual.")]
        if not_visual or unexpected:
            raise ValueError(f"{path}: weights do not fit its config: missing {not_visual[:6]}, "
                             f"unexpected {list(unexpected)[:6]}")
    return model.to(device).eval()
