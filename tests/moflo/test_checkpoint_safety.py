"""Pose-model and Point-BERT checkpoints load without unpickling: a pickled payload never runs."""

import argparse
from pathlib import Path

import pytest
import torch

from moflo.checkpoint import CHECKPOINT_FORMAT, load_pose_model
from moflo.config import PointBertConfig
from moflo.pointbert import PointBertEncoder, load_pointbert
from ovmm.safe_load import UnsafeCheckpointError

REFUSAL = r"refused to load checkpoint .*arbitrary code \(unpickling\).*weights_only=False.*torch\.save"
SMALL = PointBertConfig(num_points=256, num_groups=8, group_size=8, encoder_dim=32, trans_dim=32, depth=1,
                        num_heads=2)


class WritesMarker:
    """Unpickling this object opens (creates) its marker file: code run by merely loading a file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


def _evil(tmp_path, **fields):
    marker = tmp_path / "payload_ran"
    path = tmp_path / "evil.pt"
    torch.save({**fields, "state_dict": {}, "evil": WritesMarker(marker)}, path)
    return path, marker


def test_pose_model_loader_refuses_a_pickled_payload(tmp_path):
    path, marker = _evil(tmp_path, format=CHECKPOINT_FORMAT)
    with pytest.raises(UnsafeCheckpointError, match=REFUSAL):
        load_pose_model(path)
    assert not marker.exists()


def test_pointbert_loader_refuses_a_pickled_payload(tmp_path):
    path, marker = _evil(tmp_path)
    with pytest.raises(UnsafeCheckpointError, match=REFUSAL):
        load_pointbert(PointBertEncoder(SMALL), path)
    assert not marker.exists()


def test_official_pointbert_with_pickled_args_is_refused_then_loads_once_converted(tmp_path):
    weights = {f"module.transformer_q.{k}": v for k, v in PointBertEncoder(SMALL).state_dict().items()}
    official = tmp_path / "official.pth"
    torch.save({"base_model": weights, "epoch": 3, "args": argparse.Namespace(lr=1e-3)}, official)
    with pytest.raises(UnsafeCheckpointError, match=r"official\.pth.*argparse\.Namespace"):
        load_pointbert(PointBertEncoder(SMALL), official)
    # The conversion the message asks for: load once where trusted, keep tensors and plain data.
    trusted = torch.load(official, weights_only=False)
    torch.save({"base_model": trusted["base_model"], "epoch": trusted["epoch"]}, tmp_path / "converted.pth")
    assert load_pointbert(PointBertEncoder(SMALL), tmp_path / "converted.pth")["format"] == "official"
