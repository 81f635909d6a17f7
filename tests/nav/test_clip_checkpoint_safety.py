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


def test_clip_retriever_refuses_a_pickled_payload(tmp_path):
    import open_clip

    config = tmp_path / "ovmm-safety-tiny-clip.json"
    config.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(config)
    marker = tmp_path / "payload_ran"
    weights = tmp_path / "evil_clip.pt"
    torch.save({"state_dict": {}, "evil": WritesMarker(marker)}, weights)
    with pytest.raises(UnsafeCheckpointError, match=r"evil_clip\.pt.*arbitrary code \(unpickling\)"):
        make_retriever("clip", weights_path=weights, model_name="ovmm-safety-tiny-clip")
    assert not marker.exists()


def test_clip_text_encoder_refuses_a_pickled_payload(tmp_path):
    import open_clip

    from moflo.text import ClipTokenEncoder

    config = tmp_path / "ovmm-safety-tiny-clip-text.json"
    config.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(config)
    marker = tmp_path / "payload_ran"
    weights = tmp_path / "evil_clip_text.pt"
    torch.save({"state_dict": {}, "evil": WritesMarker(marker)}, weights)
    with pytest.raises(UnsafeCheckpointError, match=r"evil_clip_text\.pt.*arbitrary code"):
        ClipTokenEncoder("ovmm-safety-tiny-clip-text", weights_path=weights)
    assert not marker.exists()
