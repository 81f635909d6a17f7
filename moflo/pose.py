"""Pose encoding and the flow-matching arithmetic of MoFlo.

A base pose is encoded as the 4-vector ``(x_hat, y_hat, cos(heading), sin(heading))`` where
``x_hat, y_hat`` are the world-frame position mapped linearly from the kitchen's floor bounds to
[-1, 1]. Flow quantities follow the paper: ``x_t = (1 - t) x0 + t x1`` with ``x0`` the current
pose and ``x1`` the target, ``t ~ Beta(1, 4)``, the head predicts ``x1`` and the velocity is
``(x1_hat - x_t) / (1 - t)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from ovmm.world.geometry import BasePose, wrap_angle

POSE_DIM = 4


class PoseNormalizer:
    """Maps world-frame poses to the model's 4-vector encoding and back, for one kitchen.

    Args:
        bounds_m: Floor bounds ``(x_min, x_max, y_min, y_max)`` in metres (``Kitchen.bounds_m``).
    """

    def __init__(self, bounds_m: tuple[float, float, float, float]):
        x_min, x_max, y_min, y_max = (float(b) for b in bounds_m)
        if not (x_max > x_min and y_max > y_min):
            raise ValueError(f"degenerate kitchen bounds {bounds_m}")
        self.centre_m = np.array([(x_min + x_max) / 2, (y_min + y_max) / 2])
        self.half_extent_m = np.array([(x_max - x_min) / 2, (y_max - y_min) / 2])

    def encode_xyh(self, poses_xyh: np.ndarray) -> np.ndarray:
        """N x 3 ``[x_m, y_m, heading_rad]`` (world) -> N x 4 encoded float32."""
        p = np.asarray(poses_xyh, dtype=np.float64).reshape(-1, 3)
        xy = (p[:, :2] - self.centre_m) / self.half_extent_m
        return np.concatenate([xy, np.cos(p[:, 2:3]), np.sin(p[:, 2:3])], axis=1).astype(np.float32)

    def encode(self, pose: BasePose) -> np.ndarray:
        """One pose -> (4,) encoded."""
        return self.encode_xyh(pose.as_array())[0]

    def decode_xyh(self, encoded: np.ndarray) -> np.ndarray:
        """N x 4 encoded -> N x 3 world ``[x_m, y_m, heading_rad]``, heading wrapped to [-pi, pi)."""
        e = np.asarray(encoded, dtype=np.float64).reshape(-1, POSE_DIM)
        xy = e[:, :2] * self.half_extent_m + self.centre_m
        heading = np.arctan2(e[:, 3], e[:, 2])
        heading = (heading + math.pi) % (2 * math.pi) - math.pi
        return np.concatenate([xy, heading[:, None]], axis=1)

    def decode(self, encoded: np.ndarray) -> BasePose:
        """(4,) encoded -> pose; the heading comes from atan2(sin, cos), so the pair need not be unit."""
        x, y, h = self.decode_xyh(encoded)[0]
        return BasePose(float(x), float(y), wrap_angle(float(h)))


def sample_flow_time(n: int, beta_ab: tuple[float, float] = (1.0, 4.0),
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """``n`` flow times from Beta(a, b) (the paper's Beta(1, 4) has mean 0.2).

    Uses the ratio of two Gamma draws so an explicit generator makes it reproducible.
    """
    a, b = beta_ab
    ga = torch._standard_gamma(torch.full((n,), float(a)), generator=generator)
    gb = torch._standard_gamma(torch.full((n,), float(b)), generator=generator)
    return ga / (ga + gb)


def interpolate(x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Straight-line path ``x_t = (1 - t) x0 + t x1``; ``t`` has shape (B,)."""
    t = t[:, None]
    return (1 - t) * x0 + t * x1


def x1_to_velocity(x1_hat: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor,
                   min_one_minus_t: float = 1e-3) -> torch.Tensor:
    """Velocity induced by an endpoint prediction, ``(x1_hat - x_t) / max(1 - t, min)``."""
    return (x1_hat - x_t) / (1 - t).clamp_min(min_one_minus_t)[:, None]


def _weighted_mean(per_sample: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    return per_sample.mean() if weight is None else (weight * per_sample).mean()


def x1_flow_loss(x1_hat: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor,
                 weight: torch.Tensor | None = None, min_one_minus_t: float = 1e-3) -> torch.Tensor:
    """Eq. 4: ``E[w || (x1_hat - x_t) / (1 - t) - (x1 - x0) ||^2]`` with ``1 - t`` clipped."""
    x_t = interpolate(x0, x1, t)
    v_hat = x1_to_velocity(x1_hat, x_t, t, min_one_minus_t)
    return _weighted_mean(((v_hat - (x1 - x0)) ** 2).sum(-1), weight)


def velocity_flow_loss(v_hat: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor,
                       weight: torch.Tensor | None = None) -> torch.Tensor:
    """Rectified-flow loss of a velocity-parameterised head, ``E[w || v_hat - (x1 - x0) ||^2]``."""
    return _weighted_mean(((v_hat - (x1 - x0)) ** 2).sum(-1), weight)


def regression_loss(x1_hat: torch.Tensor, x1: torch.Tensor,
                    weight: torch.Tensor | None = None) -> torch.Tensor:
    """Direct endpoint regression, ``E[w || x1_hat - x1 ||^2]``."""
    return _weighted_mean(((x1_hat - x1) ** 2).sum(-1), weight)


def euler_integrate(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor,
                    steps: int) -> torch.Tensor:
    """Integrate ``dx/dt = velocity(x, t)`` from t = 0 to 1 with ``steps`` Euler steps."""
    if steps < 1:
        raise ValueError(f"need at least one Euler step, got {steps}")
    x = x0
    dt = 1.0 / steps
    for k in range(steps):
        t = torch.full((x.shape[0],), k * dt, dtype=x.dtype, device=x.device)
        x = x + dt * velocity(x, t)
    return x
