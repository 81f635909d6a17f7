"""bc-transformer checkpoints load without unpickling: a pickled payload is refused and never runs."""

from pathlib import Path

import numpy as np
import pytest
import torch

from manip.bc.checkpoint import FORMAT, load_checkpoint, read_checkpoint, save_checkpoint
from manip.bc.config import CONFIGS
from manip.bc.data import Normaliser
from manip.bc.model import BCTransformer
from manip.bc.train import train_policy
from manip.policies import make_policy
from ovmm.safe_load import UnsafeCheckpointError

SHIPPED_POLICY = Path(__file__).resolve().parents[2] / "artifacts" / "policy" / "bc_transformer.pt"
REFUSAL = (r"refused to load checkpoint .*evil\.pt.*arbitrary code \(unpickling\)"
           r".*weights_only=False.*torch\.save")


class WritesMarker:
    """Unpickling this object opens (creates) its marker file: code run by merely loading a file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


@pytest.fixture
def evil(tmp_path):
    """A policy-shaped checkpoint carrying a payload, and the marker the payload would write."""
    marker = tmp_path / "payload_ran"
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "state_dict": {}, "evil": WritesMarker(marker)}, path)
    return path, marker


def test_policy_loader_refuses_a_pickled_payload(evil):
    path, marker = evil
    with pytest.raises(UnsafeCheckpointError, match=REFUSAL):
        make_policy("bc_transformer", checkpoint=path)
    with pytest.raises(ValueError, match=REFUSAL):
        load_checkpoint(path)
    assert not marker.exists()


def test_resume_refuses_a_pickled_last_checkpoint(evil, tmp_path):
    path, marker = evil
    out = tmp_path / "run"
    out.mkdir()
    path.rename(out / "last.pt")
    demos = tmp_path / "demos.hdf5"
    demos.write_bytes(b"never read: the resume file is refused first")
    with pytest.raises(UnsafeCheckpointError, match="last.pt"):
        train_policy("tiny", demos, out, progress=False)
    assert not marker.exists()


def test_resume_checkpoint_round_trips_without_unpickling(tmp_path):
    cfg = CONFIGS["tiny"]
    model = BCTransformer(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    model(torch.zeros(1, cfg.context_frames, cfg.obs_dim), torch.zeros(1, 384))[0].sum().backward()
    opt.step()
    sched.step()
    norm = Normaliser(np.zeros(cfg.obs_dim), np.ones(cfg.obs_dim), np.zeros(7), np.ones(7))
    save_checkpoint(tmp_path / "last.pt", model, norm, 1, "0" * 64, optimizer=opt.state_dict(),
                    scheduler=sched.state_dict())
    ckpt = read_checkpoint(tmp_path / "last.pt")
    opt.load_state_dict(ckpt["optimizer"])
    sched.load_state_dict(ckpt["scheduler"])
    assert ckpt["epoch"] == 1


def test_shipped_policy_loads_weights_only():
    policy = make_policy("bc_transformer", checkpoint=SHIPPED_POLICY)
    assert policy.cfg.obs_dim == policy.normaliser.obs_mean.shape[0]
    assert read_checkpoint(SHIPPED_POLICY)["format"] == FORMAT
