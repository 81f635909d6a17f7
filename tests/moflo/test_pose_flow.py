"""Pose encoding and the flow-matching arithmetic on hand-made tensors."""

import math

import numpy as np
import pytest
import torch

from moflo.pose import (
    PoseNormalizer,
    euler_integrate,
    interpolate,
    sample_flow_time,
    x1_flow_loss,
    x1_to_velocity,
)
from ovmm.world.geometry import BasePose


def test_normalizer_round_trip_and_range():
    norm = PoseNormalizer((0.0, 6.0, 0.0, 4.0))
    enc = norm.encode(BasePose(0.0, 4.0, math.pi / 2))
    np.testing.assert_allclose(enc, [-1.0, 1.0, 0.0, 1.0], atol=1e-6)
    back = norm.decode(norm.encode(BasePose(1.5, 2.5, -3.0)))
    assert back.distance_to(BasePose(1.5, 2.5, -3.0))[0] < 1e-5
    assert abs(back.heading_rad + 3.0) < 1e-5
    # A non-unit (cos, sin) pair still decodes to a wrapped heading.
    assert -math.pi <= norm.decode(np.array([0.0, 0.0, -2.0, -1e-9])).heading_rad < math.pi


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
