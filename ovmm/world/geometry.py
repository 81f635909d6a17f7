"""SE(2) base poses and small planar-geometry helpers shared by the world and every stage."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi); angles already in range come back unchanged (the same float).

    For poses that are stored and replayed: a heading in range is never rounded.
    """
    if -math.pi <= angle_rad < math.pi:
        return angle_rad
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def wrap_angles(angles_rad) -> np.ndarray:
    """Elementwise ``(a + pi) mod 2 pi - pi``: angles (any shape) wrapped to [-pi, pi), float64.

    Vectorised, and always the formula (an angle in range may move by a rounding step), so that
    batches of candidates and differences are wrapped the same way everywhere.
    """
    return (np.asarray(angles_rad, dtype=np.float64) + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class BasePose:
    """Planar pose of the robot base in the kitchen (world) frame.

    The reference point is the mobile base's yaw pivot (the centre of the wheeled base); heading
    is the direction the robot faces, counter-clockwise from the world x axis.
    """

    x_m: float
    y_m: float
    heading_rad: float

    def as_array(self) -> np.ndarray:
        """Return ``[x_m, y_m, heading_rad]``."""
        return np.array([self.x_m, self.y_m, self.heading_rad], dtype=np.float64)

    @classmethod
    def from_array(cls, values) -> BasePose:
        """Build a pose from ``[x_m, y_m, heading_rad]``; the heading is wrapped."""
        x, y, h = (float(v) for v in values)
        return cls(x, y, wrap_angle(h))

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {"x_m": self.x_m, "y_m": self.y_m, "heading_rad": self.heading_rad}

    @classmethod
    def from_dict(cls, d: dict) -> BasePose:
        """Inverse of :meth:`to_dict`."""
        return cls(float(d["x_m"]), float(d["y_m"]), float(d["heading_rad"]))

    def T_world_base(self) -> np.ndarray:
        """3x3 homogeneous transform taking base-frame planar points to the world frame."""
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        return np.array([[c, -s, self.x_m], [s, c, self.y_m], [0.0, 0.0, 1.0]])

    def to_world(self, points_base_xy: np.ndarray) -> np.ndarray:
        """Map Nx2 base-frame points to the world frame."""
        T = self.T_world_base()
        pts = np.asarray(points_base_xy, dtype=np.float64).reshape(-1, 2)
        return pts @ T[:2, :2].T + T[:2, 2]

    def to_base(self, points_world_xy: np.ndarray) -> np.ndarray:
        """Map Nx2 world-frame points to this pose's base frame."""
        T = self.T_world_base()
        pts = np.asarray(points_world_xy, dtype=np.float64).reshape(-1, 2)
        return (pts - T[:2, 2]) @ T[:2, :2]

    def distance_to(self, other: BasePose) -> tuple[float, float]:
        """Return (position error in metres, absolute heading error in radians)."""
        d = math.hypot(self.x_m - other.x_m, self.y_m - other.y_m)
        return d, abs(wrap_angle(self.heading_rad - other.heading_rad))
