"""Pose encoding and the flow-matching arithmetic of MoFlo.

Frame: every pose is encoded in the robot-centric frame of the capture pose ``x0``, the pose the
ego cloud was back-projected from (the cloud's base frame). A pose ``p`` (world) becomes the
4-vector ``(dx / s, dy / s, cos(dh), sin(dh))`` of ``x0^-1 o p``: ``(dx, dy)`` its position in
``x0``'s base frame (x forward, y left), ``dh`` its heading relative to ``x0``'s, and ``s`` the
fixed position scale :attr:`moflo.config.HeadConfig.pose_scale_m` (metres per encoded unit). So
``x0`` itself always encodes as the origin :data:`ORIGIN` ``(0, 0, 1, 0)``, and decoding maps back
to the world through ``x0``. Why: the head sees the cloud only in that frame, and with ``x0`` fixed
at the origin the ideal x1-predictor is a function of (observation, instruction) alone, the flow
paths are straight in this frame for any number of Euler steps, and the whole mapping is
equivariant to moving and turning the robot and the kitchen together (held-out layouts differ
only by where fixtures sit relative to the robot).

Flow quantities follow the paper: ``x_t = (1 - t) x0 + t x1`` with ``x0`` the current pose (the
origin) and ``x1`` the target, ``t ~ Beta(1, 4)``, the head predicts ``x1`` and the velocity is
``(x1_hat - x_t) / (1 - t)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from ovmm.world.geometry import BasePose, wrap_angle, wrap_angles

POSE_DIM = 4
#: The encoding of the capture pose x0 in its own frame.
ORIGIN = np.array([0.0, 0.0, 1.0, 0.0], dtype=np.float32)


def encode_relative(x0_xyh: np.ndarray, poses_xyh: np.ndarray, scale_m: float) -> np.ndarray:
    """World poses -> 4-vectors in the frame of their capture poses.

    Args:
        x0_xyh: (N, 3) or (3,) world capture poses ``[x_m, y_m, heading_rad]`` (one per row, or
            one for all rows).
        poses_xyh: (N, 3) world poses to encode.
        scale_m: Metres per encoded position unit.

    Returns:
        (N, 4) float32 ``(dx / s, dy / s, cos dh, sin dh)`` of ``x0^-1 o pose``.
    """
    p = np.asarray(poses_xyh, dtype=np.float64).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(x0_xyh, dtype=np.float64).reshape(-1, 3), p.shape)
    c, s = np.cos(o[:, 2]), np.sin(o[:, 2])
    d = p[:, :2] - o[:, :2]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]) / scale_m
    dh = p[:, 2] - o[:, 2]
    return np.column_stack([local, np.cos(dh), np.sin(dh)]).astype(np.float32)


def decode_relative(x0_xyh: np.ndarray, encoded: np.ndarray, scale_m: float) -> np.ndarray:
    """Inverse of :func:`encode_relative`: (N, 4) -> (N, 3) world poses, heading wrapped to [-pi, pi).

    The heading comes from atan2(sin, cos), so the pair need not be unit.
    """
    e = np.asarray(encoded, dtype=np.float64).reshape(-1, POSE_DIM)
    o = np.broadcast_to(np.asarray(x0_xyh, dtype=np.float64).reshape(-1, 3), (len(e), 3))
    c, s = np.cos(o[:, 2]), np.sin(o[:, 2])
    lx, ly = e[:, 0] * scale_m, e[:, 1] * scale_m
    xy = np.column_stack([o[:, 0] + c * lx - s * ly, o[:, 1] + s * lx + c * ly])
    heading = o[:, 2] + np.arctan2(e[:, 3], e[:, 2])
    heading = wrap_angles(heading)
    return np.concatenate([xy, heading[:, None]], axis=1)


class RelativePoseCodec:
    """Encodes world poses in the robot-centric frame of one capture pose ``x0`` and decodes back.

    Args:
        origin: The capture pose (where the observation was taken), world frame.
        scale_m: Metres per encoded position unit (``HeadConfig.pose_scale_m``).
    """

    def __init__(self, origin: BasePose, scale_m: float):
        if not scale_m > 0:
            raise ValueError(f"pose scale must be positive, got {scale_m}")
        self.origin = origin
        self.scale_m = float(scale_m)
        self._o = origin.as_array()

    def encode_xyh(self, poses_xyh: np.ndarray) -> np.ndarray:
        """N x 3 world ``[x_m, y_m, heading_rad]`` -> N x 4 encoded float32."""
        return encode_relative(self._o, poses_xyh, self.scale_m)

    def encode(self, pose: BasePose) -> np.ndarray:
        """One world pose -> (4,) encoded (the origin itself gives :data:`ORIGIN`)."""
        return self.encode_xyh(pose.as_array())[0]

    def decode_xyh(self, encoded: np.ndarray) -> np.ndarray:
        """N x 4 encoded -> N x 3 world ``[x_m, y_m, heading_rad]``, heading wrapped to [-pi, pi)."""
        return decode_relative(self._o, encoded, self.scale_m)

    def decode(self, encoded: np.ndarray) -> BasePose:
        """(4,) encoded -> world pose."""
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
    """Straight-line path ``x_t = (1 - t) x0 + t x1``; ``t`` has the poses' shape less the last axis."""
    t = t[..., None]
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
