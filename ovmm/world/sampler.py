"""Candidate base poses in front of a fixture and fast footprint collision tests on the occupancy map.

Poses are N x 3 world-frame ``[x_m, y_m, heading_rad]`` arrays. A fixture's frame has its origin
at the centre of its module's front face on the floor, ``forward`` pointing into the counter
(the heading of a robot facing it) and ``right`` to the right of that robot.
"""

from __future__ import annotations

import math

import numpy as np

from ovmm.world.geometry import BasePose, wrap_angles
from ovmm.world.kitchen import FixtureSpec
from ovmm.world.occupancy import Footprint, OccupancyMap

#: Heading spread of every sampler: within +-60 deg of facing the fixture (the paper's bound).
HEADING_TOLERANCE_RAD = math.radians(60.0)


def fixture_frame(fixture: FixtureSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(front-face centre xy, forward unit vector, right unit vector) of a fixture, world frame."""
    h = fixture.facing_heading_rad
    return (np.asarray(fixture.front_xy_m, dtype=np.float64), np.array([math.cos(h), math.sin(h)]),
            np.array([math.sin(h), -math.cos(h)]))


def poses_in_front(fixture: FixtureSpec, standoff_m: np.ndarray, lateral_m: np.ndarray,
                   heading_offset_rad: np.ndarray) -> np.ndarray:
    """Poses ``standoff_m`` back from the front face, ``lateral_m`` to the right, facing + offset."""
    front, fwd, right = fixture_frame(fixture)
    xy = front - np.asarray(standoff_m)[:, None] * fwd + np.asarray(lateral_m)[:, None] * right
    return np.column_stack([xy, wrap_angles(fixture.facing_heading_rad + np.asarray(heading_offset_rad))])


def collision_free(poses_xyh: np.ndarray, occupancy: OccupancyMap, footprint: Footprint,
                   clearance_m: float = 0.0) -> np.ndarray:
    """Per pose: the footprint rectangle covers no occupied cell (and stays on the map).

    Poses whose three-circle cover is clear by the distance field are free without further
    work; the rest get the exact grid test of ``OccupancyMap.footprint_collides``.
    """
    poses = np.asarray(poses_xyh, dtype=np.float64).reshape(-1, 3)
    fp = footprint.inflated(clearance_m)
    centres_base, radius = fp.cover_circles(3)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    cx = poses[:, None, 0] + c[:, None] * centres_base[:, 0] - s[:, None] * centres_base[:, 1]
    cy = poses[:, None, 1] + s[:, None] * centres_base[:, 0] + c[:, None] * centres_base[:, 1]
    rc = occupancy.world_to_cell(np.column_stack([cx.ravel(), cy.ravel()]))
    rows, cols = occupancy.shape
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
    clear = np.zeros(len(rc), dtype=bool)
    # The field is measured from a cell's centre; a circle centre may sit half a cell diagonal away.
    slack = occupancy.resolution_m * math.sqrt(0.5)
    clear[inside] = occupancy.distance_field_m[rc[inside, 0], rc[inside, 1]] > radius + slack
    free = clear.reshape(len(poses), 3).all(1)
    for i in np.flatnonzero(~free):
        free[i] = not occupancy.footprint_collides(BasePose.from_array(poses[i]), footprint, clearance_m)
    return free


def layout_aware_candidates(fixture: FixtureSpec, occupancy: OccupancyMap, footprint: Footprint,
                            rng: np.random.Generator, n: int,
                            standoff_range_m: tuple[float, float] = (0.3, 1.3),
                            lateral_margin_m: float = 0.3, max_rounds: int = 20) -> np.ndarray:
    """N2M-style candidates: collision-free floor in front of the fixture, heading within +-60 deg of facing.

    Positions are uniform over the band ``standoff_range_m`` back from the fixture's front face
    and its width plus ``lateral_margin_m`` on each side; rejected ones are resampled for up to
    ``max_rounds`` rounds, so fewer than ``n`` may come back in a cramped layout.
    """
    half_width = fixture.width_m / 2 + lateral_margin_m
    found = []
    count = 0
    for _ in range(max_rounds):
        need = 2 * (n - count)
        poses = poses_in_front(fixture, rng.uniform(*standoff_range_m, need),
                               rng.uniform(-half_width, half_width, need),
                               rng.uniform(-HEADING_TOLERANCE_RAD, HEADING_TOLERANCE_RAD, need))
        ok = poses[collision_free(poses, occupancy, footprint)]
        found.append(ok)
        count += len(ok)
        if count >= n:
            break
    return np.concatenate(found)[:n]


def nearest_free_pose(pose: BasePose, occupancy: OccupancyMap, footprint: Footprint, radius_m: float,
                      step_m: float = 0.02) -> tuple[BasePose | None, float]:
    """The collision-free pose nearest ``pose`` (same heading) within ``radius_m``, and how far it moved.

    Positions on a ``step_m`` grid around the pose are tried nearest first; ``(None, inf)`` when
    none within the radius is free. A free ``pose`` comes back unchanged (distance 0).
    """
    if collision_free(pose.as_array()[None], occupancy, footprint)[0]:
        return pose, 0.0
    n = int(math.floor(radius_m / step_m))
    g = np.arange(-n, n + 1) * step_m
    dx, dy = (a.ravel() for a in np.meshgrid(g, g))
    d = np.hypot(dx, dy)
    keep = (d <= radius_m + 1e-12) & (d > 0)
    order = np.argsort(d[keep], kind="stable")
    dx, dy, d = dx[keep][order], dy[keep][order], d[keep][order]
    cands = np.column_stack([pose.x_m + dx, pose.y_m + dy, np.full(len(d), pose.heading_rad)])
    free = collision_free(cands, occupancy, footprint)
    if not free.any():
        return None, math.inf
    i = int(np.argmax(free))
    return BasePose.from_array(cands[i]), float(d[i])
