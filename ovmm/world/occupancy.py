"""2D occupancy map of the static kitchen and the robot's footprint, for planning and placement.

The map is a boolean grid in the world frame: cell ``[row, col]`` covers
``x in [origin_x + col * res, origin_x + (col + 1) * res)`` and the same for ``y`` with ``row``.
``True`` means occupied. Anything outside the grid counts as occupied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from ovmm.world.geometry import BasePose

#: Resolution of the shipped kitchens' occupancy maps.
DEFAULT_RESOLUTION_M = 0.02


@dataclass(frozen=True)
class Footprint:
    """Axis-aligned rectangle of the robot base in its own base frame (metres)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float

    def inflated(self, clearance_m: float) -> Footprint:
        """The same rectangle grown by ``clearance_m`` on every side."""
        c = clearance_m
        return Footprint(self.x_min_m - c, self.x_max_m + c, self.y_min_m - c, self.y_max_m + c)

    def corners_base(self) -> np.ndarray:
        """4x2 corners, counter-clockwise."""
        return np.array(
            [
                [self.x_min_m, self.y_min_m],
                [self.x_max_m, self.y_min_m],
                [self.x_max_m, self.y_max_m],
                [self.x_min_m, self.y_max_m],
            ]
        )

    def corners_world(self, pose: BasePose) -> np.ndarray:
        """4x2 corners of the footprint placed at ``pose``."""
        return pose.to_world(self.corners_base())

    def sample_points_base(self, spacing_m: float) -> np.ndarray:
        """A grid of points covering the rectangle, edges included, at most ``spacing_m`` apart."""
        nx = max(2, math.ceil((self.x_max_m - self.x_min_m) / spacing_m) + 1)
        ny = max(2, math.ceil((self.y_max_m - self.y_min_m) / spacing_m) + 1)
        xs = np.linspace(self.x_min_m, self.x_max_m, nx)
        ys = np.linspace(self.y_min_m, self.y_max_m, ny)
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    def cover_circles(self, n: int = 3) -> tuple[np.ndarray, float]:
        """``n`` equal circles along the long axis whose union contains the rectangle.

        Returns (centres as n x 2 in the base frame, radius in metres). Planners use this cover
        with a distance field: it is conservative, never smaller than the rectangle.
        """
        lx, ly = self.x_max_m - self.x_min_m, self.y_max_m - self.y_min_m
        cx, cy = (self.x_max_m + self.x_min_m) / 2, (self.y_max_m + self.y_min_m) / 2
        along_x = lx >= ly
        long_len, short_len = (lx, ly) if along_x else (ly, lx)
        seg = long_len / n
        offsets = (np.arange(n) + 0.5) * seg - long_len / 2
        if along_x:
            centres = np.stack([cx + offsets, np.full(n, cy)], axis=1)
        else:
            centres = np.stack([np.full(n, cx), cy + offsets], axis=1)
        radius = math.hypot(seg / 2, short_len / 2)
        return centres, radius


@dataclass(frozen=True)
class OccupancyMap:
    """Boolean occupancy grid in the world frame (``True`` = occupied)."""

    grid: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.grid.shape

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) covered by the grid."""
        x0, y0 = self.origin_xy_m
        rows, cols = self.grid.shape
        return x0, x0 + cols * self.resolution_m, y0, y0 + rows * self.resolution_m

    @classmethod
    def from_boxes(
        cls,
        bounds_m: tuple[float, float, float, float],
        boxes: list[tuple[float, float, float, float, float]],
        resolution_m: float = DEFAULT_RESOLUTION_M,
    ) -> OccupancyMap:
        """Rasterise oriented boxes ``(cx, cy, half_x, half_y, yaw_rad)`` into a grid.

        A cell is occupied when any part of it overlaps a box (the boxes are grown by half a cell
        before their centres are tested), so the map never under-reports an obstacle.
        """
        x_min, x_max, y_min, y_max = bounds_m
        cols = int(math.ceil((x_max - x_min) / resolution_m))
        rows = int(math.ceil((y_max - y_min) / resolution_m))
        xs = x_min + (np.arange(cols) + 0.5) * resolution_m
        ys = y_min + (np.arange(rows) + 0.5) * resolution_m
        gx, gy = np.meshgrid(xs, ys)
        grid = np.zeros((rows, cols), dtype=bool)
        pad = resolution_m * math.sqrt(0.5)
        for cx, cy, hx, hy, yaw in boxes:
            c, s = math.cos(yaw), math.sin(yaw)
            dx, dy = gx - cx, gy - cy
            lx = c * dx + s * dy
            ly = -s * dx + c * dy
            grid |= (np.abs(lx) <= hx + pad) & (np.abs(ly) <= hy + pad)
        return cls(grid=grid, resolution_m=resolution_m, origin_xy_m=(x_min, y_min))

    def world_to_cell(self, xy_world: np.ndarray) -> np.ndarray:
        """Nx2 world points to Nx2 integer (row, col) indices (may be out of range)."""
        xy = np.asarray(xy_world, dtype=np.float64).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.origin_xy_m[0]) / self.resolution_m).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin_xy_m[1]) / self.resolution_m).astype(np.int64)
        return np.stack([row, col], axis=1)

    def cell_centre_world(self, row: int, col: int) -> tuple[float, float]:
        """World (x, y) of a cell's centre."""
        return (
            self.origin_xy_m[0] + (col + 0.5) * self.resolution_m,
            self.origin_xy_m[1] + (row + 0.5) * self.resolution_m,
        )

    def occupied_points(self, xy_world: np.ndarray) -> np.ndarray:
        """Boolean per point: occupied, or outside the map."""
        rc = self.world_to_cell(xy_world)
        rows, cols = self.grid.shape
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
        out = np.ones(len(rc), dtype=bool)
        out[inside] = self.grid[rc[inside, 0], rc[inside, 1]]
        return out

    @cached_property
    def distance_field_m(self) -> np.ndarray:
        """Per cell, the distance in metres from its centre to the nearest occupied cell or edge."""
        free = (~self.grid).astype(np.uint8)
        free = np.pad(free, 1, constant_values=0)  # the map edge is an obstacle
        dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
        # distanceTransform measures centre-to-centre in cells; the nearest point of an obstacle
        # cell can be up to half a cell diagonal closer, so subtract that for a lower bound.
        return np.maximum(dist - math.sqrt(0.5), 0.0).astype(np.float64) * self.resolution_m

    @cached_property
    def signed_distance_m(self) -> np.ndarray:
        """Per cell, metres from its centre to the nearest occupied cell, negative inside obstacles.

        Unlike :attr:`distance_field_m` it has a gradient inside an obstacle too (pointing out),
        which a surface normal at a point on or in a counter needs.
        """
        outside = cv2.distanceTransform(np.pad((~self.grid).astype(np.uint8), 1), cv2.DIST_L2, 5)
        inside = cv2.distanceTransform(np.pad(self.grid.astype(np.uint8), 1, constant_values=1),
                                       cv2.DIST_L2, 5)
        return (outside - inside)[1:-1, 1:-1].astype(np.float64) * self.resolution_m

    def footprint_collides(
        self, pose: BasePose, footprint: Footprint, clearance_m: float = 0.0
    ) -> bool:
        """Exact-on-the-grid footprint test: any grid cell under the inflated rectangle occupied.

        Samples the rectangle at a quarter of a cell, so no cell it covers is missed by more than
        that; this is the slow reference check, not the one a planner calls per state.
        """
        return bool(self.footprints_collide([pose], footprint, clearance_m)[0])

    def footprints_collide(self, poses, footprint: Footprint, clearance_m: float = 0.0) -> np.ndarray:
        """:meth:`footprint_collides` of several poses, as a boolean array.

        A pose whose cell lies farther from every obstacle (:attr:`distance_field_m`, a lower
        bound) than the footprint reaches from the pose, plus the half diagonal from the pose to
        its cell's centre, is free without sampling: the sampled test cannot find an occupied cell
        there, so the answer is the same. The others are sampled.
        """
        out = np.zeros(len(poses), dtype=bool)
        if not len(poses):
            return out
        fp = footprint.inflated(clearance_m)
        reach_m = float(np.hypot(*fp.corners_base().T).max())
        xy = np.array([[p.x_m, p.y_m] for p in poses], dtype=np.float64)
        rc = self.world_to_cell(xy)
        rows, cols = self.grid.shape
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
        clear = np.zeros(len(poses), dtype=bool)
        half_diagonal_m = self.resolution_m * math.sqrt(0.5)
        clear[inside] = self.distance_field_m[rc[inside, 0], rc[inside, 1]] > reach_m + half_diagonal_m + 1e-9
        sample = np.flatnonzero(~clear)
        if len(sample):
            pts_base = fp.sample_points_base(self.resolution_m / 4)
            for i in sample:
                out[i] = self.occupied_points(poses[i].to_world(pts_base)).any()
        return out

    def free_mask_for(self, footprint: Footprint, clearance_m: float = 0.0) -> np.ndarray:
        """Cells where a footprint's circle cover fits at every heading (a quick free-space mask)."""
        _, radius = footprint.inflated(clearance_m).cover_circles(1)
        return self.distance_field_m > radius
