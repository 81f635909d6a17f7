"""Loading checkpoints without unpickling: the one place that says why a file is refused and how to fix it.

Every checkpoint the harness reads (a scenario's ``policy.checkpoint``, pose models, Point-BERT
weights, resume files, CLIP weights) may name any file, and full unpickling of a file can run
arbitrary code. So each is read with ``torch.load(..., weights_only=True)``, which rebuilds only
tensors and plain Python data; a file that needs more is refused with
:class:`UnsafeCheckpointError`, whose message says how to convert a trusted file once.

A leaf module: it imports nothing from the rest of ovmm, and torch only when a file is loaded.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

#: What torch puts in the UnpicklingError of a weights-only load that met a non-allowed object.
_WEIGHTS_ONLY_FAILED = "Weights only load failed"


class UnsafeCheckpointError(ValueError):
    """A checkpoint that only full unpickling (which can run arbitrary code) could load."""


def refusal_message(path: str | Path, detail: str = "") -> str:
    """Why ``path`` was refused and how to convert it (the text of :class:`UnsafeCheckpointError`).

    Args:
        path: The refused file.
        detail: torch's ``WeightsUnpickler error`` line (names the object that was not allowed).
    """
    found = f" ({detail})" if detail else ""
    return (f"refused to load checkpoint {path}: it holds pickled Python objects beyond tensors and plain "
            f"data{found}, and loading it would run arbitrary code (unpickling). If you trust the file, "
            "convert it once in a trusted Python session: `ckpt = torch.load(path, weights_only=False)`, "
            "then re-save only the state dict tensors and plain Python types (dict, list, tuple, str, int, "
            "float, bool, None) with `torch.save({...}, new_path)`, and point the setting at new_path")


def _detail(exc: BaseException) -> str:
    match = re.search(r"WeightsUnpickler error: (.*?)(?: was not an allowed global|\n|$)", str(exc))
    return match.group(1).strip() if match else ""


@contextmanager
def refuse_unpickling(path: str | Path) -> Iterator[None]:
    """Turn a weights-only load's refusal inside the block into :class:`UnsafeCheckpointError`.

    For loads done by a library (open_clip) with ``weights_only=True``; other errors pass through.

    Args:
        path: The file loaded inside the block (named in the error).

    Raises:
        UnsafeCheckpointError: The file needs full unpickling.
    """
    try:
        yield
    except pickle.UnpicklingError as exc:
        if _WEIGHTS_ONLY_FAILED not in str(exc):
            raise
        raise UnsafeCheckpointError(refusal_message(path, _detail(exc))) from None


def load_weights_only(path: str | Path, map_location: str = "cpu"):
    """``torch.load(path, weights_only=True)``, refusing a file that needs full unpickling.

    Args:
        path: Checkpoint file.
        map_location: Where tensors are loaded.

    Returns:
        What the file holds: tensors and plain Python data only.

    Raises:
        UnsafeCheckpointError: The file holds other pickled objects (the message says how to
            convert a trusted one); no code from the file has run.
        ValueError: The file is no torch checkpoint at all (a text file, an image).
    """
    import torch

    if not _looks_like_torch_file(path):
        raise ValueError(f"{path} is not a torch checkpoint file (neither torch's zip format nor a pickle)")
    with refuse_unpickling(path):
        return torch.load(path, map_location=map_location, weights_only=True)


def _looks_like_torch_file(path: str | Path) -> bool:
    """Whether a file is in torch's zip format or a (legacy) pickle, by its first bytes."""
    with open(path, "rb") as f:
        head = f.read(4)
    return head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"


def checkpoint_file_problem(value: str, expected_format: str | None = None, kind: str = "",
                            missing: str = " (leave it unset for the shipped weights)"
                            ) -> tuple[object, str | None]:
    """(contents, None) for a readable checkpoint a setting names, or (None, what is wrong).

    What a scenario checks before any work: the file exists, loads without unpickling, and (with
    ``expected_format``) holds that ``format``; ``kind`` names the checkpoint in the message.
    """
    path = Path(value).expanduser()
    if not path.is_file():
        return None, f"no such file {value!r}{missing}"
    try:
        blob = load_weights_only(path)
    except UnsafeCheckpointError as exc:
        return None, f"{value!r} is refused: {exc}"
    except Exception as exc:  # noqa: BLE001  (any unreadable file is the user's input error)
        return None, f"{value!r} cannot be read as a torch checkpoint ({type(exc).__name__}: {exc})"
    fmt = blob.get("format") if isinstance(blob, dict) else None
    if expected_format is not None and fmt != expected_format:
        return None, f"{value!r} is not a {kind} checkpoint (format {fmt!r}, expected {expected_format!r})"
    return blob, None
