"""Pose encoding and the flow-matching arithmetic on hand-made tensors."""

import math

import numpy as np
import pytest
import torch

from moflo.pose import (
    ORIGIN,
    RelativePoseCodec,
    decode_relative,
    encode_relative,
    euler_integrate,
    interpolate,
    sample_flow_time,
    x1_flow_loss,
    x1_to_velocity,
)
from ovmm.world.geometry import BasePose


def _random_poses(n, seed):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-4, 4, (n, 2)), rng.uniform(-math.pi, math.pi, n)])


def test_relative_encoding_round_trip_and_origin():
    x0 = BasePose(1.5, 2.5, 2.0)
    codec = RelativePoseCodec(x0, scale_m=1.0)
    np.testing.assert_allclose(codec.encode(x0), ORIGIN, atol=1e-6)  # x0 is its own origin
    # One metre ahead of x0, turned left 90 deg: (1, 0) in the base frame, relative heading +90 deg.
    ahead = BasePose(1.5 + math.cos(2.0), 2.5 + math.sin(2.0), 2.0 + math.pi / 2)
    np.testing.assert_allclose(codec.encode(ahead), [1.0, 0.0, 0.0, 1.0], atol=1e-6)
    poses = _random_poses(50, 0)
    back = codec.decode_xyh(codec.encode_xyh(poses))
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-5)
    np.testing.assert_allclose(np.cos(back[:, 2] - poses[:, 2]), 1.0, atol=1e-6)
    assert (back[:, 2] >= -math.pi).all() and (back[:, 2] < math.pi).all()
    # The stated scale: 2 m per unit halves the position part, leaves the heading part.
    half = RelativePoseCodec(x0, scale_m=2.0).encode(ahead)
    np.testing.assert_allclose(half, [0.5, 0.0, 0.0, 1.0], atol=1e-6)
    # A non-unit (cos, sin) pair still decodes to a wrapped heading.
    assert -math.pi <= codec.decode(np.array([0.0, 0.0, -2.0, -1e-9])).heading_rad < math.pi
    with pytest.raises(ValueError, match="positive"):
        RelativePoseCodec(x0, 0.0)


def test_relative_encoding_is_equivariant_to_moving_x0_and_x1_together():
    x0, x1 = _random_poses(40, 1), _random_poses(40, 2)
    enc = encode_relative(x0, x1, 1.0)
    for tx, ty, rot in [(3.0, -1.0, 0.0), (0.0, 0.0, 1.1), (-2.5, 4.0, -2.7)]:
        c, s = math.cos(rot), math.sin(rot)

        def move(p, tx=tx, ty=ty, c=c, s=s, rot=rot):
            return np.column_stack([c * p[:, 0] - s * p[:, 1] + tx, s * p[:, 0] + c * p[:, 1] + ty,
                                    p[:, 2] + rot])

        np.testing.assert_allclose(encode_relative(move(x0), move(x1), 1.0), enc, atol=1e-5)
        # Decoding with the moved x0 gives the moved x1.
        back = decode_relative(move(x0), enc, 1.0)
        np.testing.assert_allclose(back[:, :2], move(x1)[:, :2], atol=1e-5)


def test_beta_1_4_flow_time():
    t = sample_flow_time(40_000, (1.0, 4.0), torch.Generator().manual_seed(0))
    assert t.min() >= 0 and t.max() <= 1
    assert abs(t.mean().item() - 0.2) < 0.005  # Beta(1, 4) mean 1 / 5
    assert abs((t < 0.5).float().mean().item() - (1 - 0.5 ** 4)) < 0.01  # CDF 1 - (1 - t)^4


def test_x1_prediction_inverts_to_the_velocity():
    x0 = torch.tensor([[0.1, -0.2, 1.0, 0.0], [0.5, 0.5, 0.0, 1.0]])
    x1 = torch.tensor([[0.4, 0.2, 0.0, 1.0], [-0.5, 0.1, 1.0, 0.0]])
    t = torch.tensor([0.3, 0.8])
    x_t = interpolate(x0, x1, t)
    torch.testing.assert_close(x1_to_velocity(x1, x_t, t), x1 - x0)
    assert x1_flow_loss(x1, x0, x1, t).item() == pytest.approx(0.0, abs=1e-10)


def test_loss_on_hand_made_numbers():
    x0 = torch.zeros(1, 4)
    x1 = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    t = torch.tensor([0.5])
    # x_t = (0.5, 0, 0, 0); x1_hat = (0.75, 0.5, 0, 0) -> v_hat = (0.5, 1, 0, 0); target (1, 0, 0, 0).
    x1_hat = torch.tensor([[0.75, 0.5, 0.0, 0.0]])
    assert x1_flow_loss(x1_hat, x0, x1, t).item() == pytest.approx(0.25 + 1.0)
    assert x1_flow_loss(x1_hat, x0, x1, t, weight=torch.tensor([0.3])).item() == pytest.approx(0.3 * 1.25)
    # 1 - t is clipped at 1e-3, so t = 1 stays finite.
    assert torch.isfinite(x1_flow_loss(x1_hat, x0, x1, torch.tensor([1.0])))


def test_euler_integration():
    x0 = torch.zeros(2, 4)
    v = torch.ones(2, 4)
    torch.testing.assert_close(euler_integrate(lambda x, t: v, x0, 5), x0 + v)
    # With x1 prediction, one step from t = 0 lands on the prediction itself.
    x1_hat = torch.full((2, 4), 0.7)
    one = euler_integrate(lambda x, t: x1_to_velocity(x1_hat, x, t), x0, 1)
    torch.testing.assert_close(one, x1_hat)
