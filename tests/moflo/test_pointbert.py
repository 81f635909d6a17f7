"""Point-BERT tokens, checkpoints (own and official layouts) and masked-point pretraining."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from moflo.config import PointBertConfig
from moflo.pointbert import (
    MaskedPointPretrainer,
    PointBertEncoder,
    farthest_point_sample,
    load_pointbert,
    prepare_points,
    save_pointbert,
)

SMALL = PointBertConfig(num_points=512, num_groups=64, group_size=8, encoder_dim=32, trans_dim=32, depth=1,
                        num_heads=2)


def _cloud(n=512, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.cat([torch.rand(2, n, 3, generator=g) * 3, torch.rand(2, n, 3, generator=g)], -1)


def test_65_tokens():
    enc = PointBertEncoder(SMALL).eval()
    out = enc(_cloud())
    assert enc.num_tokens == 65
    assert out.shape == (2, 65, 32)
    assert torch.isfinite(out).all()


def test_farthest_point_sample_spreads_out():
    xyz = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [1.0, 0, 0], [0.5, 0, 0]]])
    assert farthest_point_sample(xyz, 3)[0].tolist() == [0, 2, 3]


def test_farthest_point_sample_batch_rows_match_single_clouds():
    from moflo.pointbert import _fps_torch

    rng = np.random.default_rng(0)
    # Coordinates on a 1 cm grid: many equal distances, where a changed summation order would show.
    clouds = np.round(rng.normal(size=(8, 2048, 3)) * [2.0, 1.0, 0.5], 2).astype(np.float32) / 3.0
    xyz = torch.from_numpy(clouds)
    batch = farthest_point_sample(xyz, 64)
    for i in range(len(clouds)):
        assert torch.equal(batch[i], farthest_point_sample(xyz[i:i + 1], 64)[0])
    assert torch.equal(batch, _fps_torch(xyz, 64))


@pytest.mark.parametrize("matmul_dtype", [torch.float32, torch.bfloat16])
def test_fast_inference_paths_match_the_reference(monkeypatch, matmul_dtype):
    from moflo import pointbert
    from moflo.pointbert import _fps_torch, group_centres

    monkeypatch.setattr(pointbert, "INFERENCE_MATMUL_DTYPE", matmul_dtype)
    tol = 1e-5 if matmul_dtype == torch.float32 else 3e-2  # bf16: ~0.3 % per matmul

    torch.manual_seed(0)
    enc = PointBertEncoder(SMALL).eval()
    enc.encoder.first_conv[1].running_mean.uniform_(-0.5, 0.5)  # non-trivial BatchNorm statistics
    enc.encoder.second_conv[1].running_var.uniform_(0.5, 2.0)
    cloud = _cloud()
    xyz = cloud[..., :3] / SMALL.xyz_scale_m
    assert torch.equal(farthest_point_sample(xyz, 64), _fps_torch(xyz, 64))  # numpy path == torch path
    feats, _, _ = enc.group(cloud)
    with torch.no_grad():
        fast = enc.encoder(feats)
    with torch.enable_grad():
        reference = enc.encoder(feats).detach()  # the conv path (taken when gradients are on)
    torch.testing.assert_close(fast, reference, atol=tol * float(reference.abs().max()), rtol=tol)
    with torch.no_grad():
        tokens, centres = enc.encode_with_centres(cloud)
    torch.testing.assert_close(tokens, enc(cloud), atol=tol, rtol=tol)
    torch.testing.assert_close(centres, group_centres(cloud, SMALL))


def test_prepare_points_fixed_size():
    rng = np.random.default_rng(0)
    assert prepare_points(np.random.rand(10, 6), 32, rng).shape == (32, 6)
    assert prepare_points(np.random.rand(100, 6), 32, rng).shape == (32, 6)
    with pytest.raises(ValueError, match="empty"):
        prepare_points(np.zeros((0, 6)), 32, rng)


def test_own_checkpoint_round_trip_and_mismatch(tmp_path):
    enc = PointBertEncoder(SMALL).eval()
    save_pointbert(enc, tmp_path / "pb.pt")
    other = PointBertEncoder(SMALL).eval()
    assert load_pointbert(other, tmp_path / "pb.pt")["format"] == "moflo"
    x = _cloud()
    torch.testing.assert_close(enc(x), other(x))
    wider = PointBertEncoder(replace(SMALL, trans_dim=48))
    with pytest.raises(ValueError, match="trans_dim: 32 \\(checkpoint\\) vs 48"):
        load_pointbert(wider, tmp_path / "pb.pt")


def test_official_layout_maps_and_adapts_rgb(tmp_path):
    xyz_only = PointBertEncoder(replace(SMALL, in_channels=3)).eval()
    official = {f"module.transformer_q.{k}": v for k, v in xyz_only.state_dict().items()}
    official["module.transformer_q.cls_head_finetune.0.weight"] = torch.zeros(3, 3)
    official["module.transformer_k.norm.weight"] = torch.zeros(3)
    torch.save({"base_model": official, "epoch": 3}, tmp_path / "official.pth")
    rgb = PointBertEncoder(SMALL).eval()
    report = load_pointbert(rgb, tmp_path / "official.pth")
    assert report["format"] == "official" and report["adapted"]
    assert len(report["ignored"]) == 2
    # Zero rgb weights: colours do not change the tokens; geometry gives the xyz encoder's tokens.
    x = _cloud()
    x2 = x.clone()
    x2[..., 3:] = torch.rand_like(x2[..., 3:])
    torch.testing.assert_close(rgb(x), rgb(x2))
    torch.testing.assert_close(rgb(x), xyz_only(x[..., :3]))
    deeper = PointBertEncoder(replace(SMALL, depth=2))
    with pytest.raises(ValueError, match="missing keys.*'depth': 1"):
        load_pointbert(deeper, tmp_path / "official.pth")


def test_masked_point_pretraining_lowers_the_loss():
    torch.manual_seed(0)
    cfg = replace(SMALL, num_groups=16, group_size=16)
    model = MaskedPointPretrainer(PointBertEncoder(cfg), mask_ratio=0.5, decoder_depth=1)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    x = _cloud(256)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(30):
        loss = model(x, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3])
