"""The CLIP retriever reads its weights without unpickling: a pickled payload never runs."""

import json
from pathlib import Path

import pytest
import torch

from nav.retrieval import make_retriever
from ovmm.safe_load import UnsafeCheckpointError

#: A random CLIP small enough to build in well under a second.
TINY_CLIP = {"embed_dim": 16,
             "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
             "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}


class WritesMarker:
    """Unpickling this object opens (creates) its marker file: code run by merely loading a file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


def _evil_tiny_clip(tmp_path: Path, name: str) -> tuple[Path, Path]:
    """A tiny CLIP architecture registered as ``name`` and a weights file whose unpickling writes a marker."""
    import open_clip

    config = tmp_path / f"{name}.json"
    config.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(config)
    marker = tmp_path / "payload_ran"
    weights = tmp_path / f"evil_{name}.pt"
    torch.save({"state_dict": {}, "evil": WritesMarker(marker)}, weights)
    return weights, marker


def test_clip_retriever_refuses_a_pickled_payload(tmp_path):
    weights, marker = _evil_tiny_clip(tmp_path, "ovmm-safety-tiny-clip")
    with pytest.raises(UnsafeCheckpointError, match=r"tiny-clip\.pt.*arbitrary code \(unpickling\)"):
        make_retriever("clip", weights_path=weights, model_name="ovmm-safety-tiny-clip")
    assert not marker.exists()


def test_clip_text_encoder_refuses_a_pickled_payload(tmp_path):
    from moflo.text import ClipTokenEncoder

    weights, marker = _evil_tiny_clip(tmp_path, "ovmm-safety-tiny-clip-text")
    with pytest.raises(UnsafeCheckpointError, match=r"evil_ovmm-safety-tiny-clip-text\.pt.*arbitrary code"):
        ClipTokenEncoder("ovmm-safety-tiny-clip-text", weights_path=weights)
    assert not marker.exists()
