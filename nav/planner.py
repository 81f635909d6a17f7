"""Collision-free base paths on the kitchen occupancy map, planned with OMPL's RRTConnect.

The base is holonomic, so a plan is a path in SE(2) over the map's bounds. When the straight
segment from start to goal is free it is returned as is; otherwise RRTConnect searches and OMPL's
path simplifier shortens the result. This module is the only place that calls OMPL.

States are checked with a hierarchical circle cover of the footprint (grown by ``clearance_m``)
against the map's distance field, which costs microseconds and is conservative: an accepted pose
has no occupied cell under its grown footprint, and the motion validator checks states close
enough together (1 cm, 1 degree) that the margin in that check also covers every pose between
them. Returned paths are therefore free everywhere, not only at their vertices.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from itertools import pairwise
from typing import Protocol

from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from nav.settings import PLANNER_SETTINGS, OmplPlannerSettings, PlannerSettings
from ovmm.world.geometry import BasePose, wrap_angle
from ovmm.world.occupancy import Footprint, OccupancyMap

ou.setLogLevel(ou.LogLevel.LOG_WARN)

#: The motion validator checks states at most this far apart in translation and in heading.
MAX_CHECK_STEP_M = 0.01
MAX_CHECK_STEP_RAD = math.radians(1.0)

# distance_field_m is a lower bound on the distance from a cell's centre to the nearest occupied
# cell. The true distance from a point to it can be smaller by sqrt(0.5) cells (the point's
# offset from its cell's centre).
_LOOKUP_SLACK_CELLS = math.sqrt(0.5)
# ... and larger by sqrt(0.5) + sqrt(0.5) cells, which bounds how conservative a lookup can be.
_LOOKUP_EXCESS_CELLS = math.sqrt(2.0)
# The circle cover is refined down to rectangles of at most this many cells a side; each leaf
# circle reaches at most ~0.4 cell beyond its rectangle.
_LEAF_SIDE_CELLS = 2.0

# A circle-cover node: centre in the base frame (m), distance-field value it needs (m), children.
_Node = tuple[float, float, float, tuple]


class PlanStatus(StrEnum):
    """Outcome of a planning query."""

    EXACT = "exact"
    APPROXIMATE = "approximate"
    FAILED = "failed"


@dataclass(frozen=True)
class PlanResult:
    """A planned base path and how it was obtained.

    Attributes:
        status: ``EXACT`` paths end at the goal; ``APPROXIMATE`` ones end where the search got
            closest to it; ``FAILED`` results have an empty path.
        reason: Human-readable explanation of the status.
        path: Dense poses from the requested start (same floats, heading wrapped to [-pi, pi))
            to the requested goal for ``EXACT`` results.
        planning_time_s: Wall-clock time of the whole query.
        length_m: Translational length of ``path``.
    """

    status: PlanStatus
    reason: str
    path: tuple[BasePose, ...]
    planning_time_s: float
    length_m: float


class BasePlanner(Protocol):
    """What :func:`make_planner` returns: a planner bound to one map and footprint."""

    def plan(self, start: BasePose, goal: BasePose) -> PlanResult:
        """Plan from ``start`` to ``goal``; never raises for an unreachable or blocked goal."""
        ...


#: Planner classes by their settings' ``type``; built as ``cls(settings, occupancy, footprint, seed=)``.
PLANNERS: dict[str, type] = {}


def register_planner(name: str, settings: type[PlannerSettings] | None = None) -> Callable[[type], type]:
    """Class decorator that makes a planner available to :func:`make_planner` as ``name``.

    ``settings`` (a :class:`~nav.settings.PlannerSettings` subclass) is what a scenario's
    ``planner: {type: name, ...}`` loads; without one the planner gets the base's fields only.
    """

    def register(cls: type) -> type:
        if name in PLANNERS:
            raise ValueError(f"planner type {name!r} is already registered")
        PLANNER_SETTINGS.register_component(name, cls, settings)
        PLANNERS[name] = cls
        return cls

    return register


def make_planner(config: PlannerSettings, occupancy: OccupancyMap, footprint: Footprint,
                 seed: int = 0) -> BasePlanner:
    """Build the planner named by ``config.type`` for this map and footprint.

    ``seed`` seeds the planner's sampling: the same seed and inputs give the same path.

    Raises:
        ValueError: ``config.type`` is not registered (the message lists the valid names), or
            ``seed`` is outside [0, 2**32 - 1).
    """
    try:
        cls = PLANNERS[config.type]
    except KeyError:
        valid = ", ".join(sorted(PLANNERS))
        raise ValueError(f"unknown planner type {config.type!r}; valid types: {valid}") from None
    if not 0 <= seed < 2**32 - 1:
        raise ValueError(f"seed must be in [0, 2**32 - 1), got {seed}")
    return cls(config, occupancy, footprint, seed=seed)


def plan_base_path(
    occupancy: OccupancyMap,
    footprint: Footprint,
    start: BasePose,
    goal: BasePose,
    config: PlannerSettings,
    seed: int = 0,
) -> PlanResult:
    """One-off query; build a planner with :func:`make_planner` to reuse it across queries."""
    return make_planner(config, occupancy, footprint, seed).plan(start, goal)


@register_planner("ompl_rrtconnect", settings=OmplPlannerSettings)
class OmplRRTConnectPlanner:
    """RRTConnect in SE(2) over the map bounds, with a fast conservative footprint check.

    The OMPL space, validity checker and distance-field lookup are built once here and reused by
    every :meth:`plan` call.
    """

    def __init__(self, config: OmplPlannerSettings, occupancy: OccupancyMap, footprint: Footprint,
                 seed: int = 0):
        self.config = config
        self.seed = seed
        self._occupancy = occupancy
        self._footprint = footprint
        x_min, x_max, y_min, y_max = occupancy.bounds_m
        res_m = occupancy.resolution_m

        grown = footprint.inflated(config.clearance_m)
        self._reach_m = max(math.hypot(x, y) for x, y in grown.corners_base())
        # Between two checked states no footprint point moves more than the translation step
        # plus the heading step times the reach, so every pose between them is within half of
        # that of one of them.
        sweep_m = (MAX_CHECK_STEP_M + MAX_CHECK_STEP_RAD * self._reach_m) / 2.0
        tree = _circle_tree(grown, _LEAF_SIDE_CELLS * res_m, _LOOKUP_SLACK_CELLS * res_m + sweep_m)
        self._is_free = _distance_field_check(occupancy, tree)
        #: Extra distance beyond ``clearance_m`` that guarantees acceptance: a pose whose
        #: footprint, grown by ``clearance_m + safety_margin_m``, overlaps no occupied cell is
        #: always accepted. Poses closer to obstacles than that may be rejected.
        self.safety_margin_m = (
            _max_bulge_m(tree, grown)
            + (_LOOKUP_SLACK_CELLS + _LOOKUP_EXCESS_CELLS) * res_m
            + sweep_m
        )

        self._space = ob.SE2StateSpace()
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, x_min)
        bounds.setHigh(0, x_max)
        bounds.setLow(1, y_min)
        bounds.setHigh(1, y_max)
        self._space.setBounds(bounds)
        self._si = ob.SpaceInformation(self._space)
        is_free = self._is_free  # the callback must not reference self: OMPL would keep it alive
        self._si.setStateValidityChecker(lambda s: is_free(s.getX(), s.getY(), s.getYaw()))
        # SE(2) splits a motion into the larger of its R^2 and SO(2) segment counts, each a
        # fraction of that subspace's extent: the map diagonal and pi.
        diagonal_m = math.hypot(x_max - x_min, y_max - y_min)
        self._si.setStateValidityCheckingResolution(MAX_CHECK_STEP_M / diagonal_m)
        self._space.getSubspace(1).setLongestValidSegmentFraction(MAX_CHECK_STEP_RAD / math.pi)
        self._si.setup()

    def is_valid(self, pose: BasePose) -> bool:
        """The planner's own (fast, conservative) state check for ``pose``."""
        return _is_finite(pose) and self._is_free(pose.x_m, pose.y_m, pose.heading_rad)

    def plan(self, start: BasePose, goal: BasePose) -> PlanResult:
        """Plan a collision-free path from ``start`` to ``goal``.

        Never raises for a blocked or unreachable goal: such queries return ``FAILED`` (or
        ``APPROXIMATE``) with the reason.
        """
        t0_s = time.perf_counter()
        start, goal = _wrapped(start), _wrapped(goal)
        for name, pose in (("start", start), ("goal", goal)):
            problem = self._pose_problem(pose)
            if problem:
                return self._result(PlanStatus.FAILED, f"{name} {problem}", [], t0_s)

        start_state, goal_state = self._state(start), self._state(goal)
        if self._si.checkMotion(start_state, goal_state):
            return self._result(PlanStatus.EXACT, "straight segment is free", [start, goal], t0_s)

        self._seed()
        pdef = ob.ProblemDefinition(self._si)
        pdef.setStartAndGoalStates(start_state, goal_state)
        planner = og.RRTConnect(self._si)
        planner.setProblemDefinition(pdef)
        planner.setup()
        budget_s = max(self.config.time_budget_s - (time.perf_counter() - t0_s), 0.0)
        status = planner.solve(budget_s)
        outcome = status.getStatus()
        if outcome == ob.PlannerStatus.EXACT_SOLUTION:
            plan_status = PlanStatus.EXACT
        elif outcome == ob.PlannerStatus.APPROXIMATE_SOLUTION:
            plan_status = PlanStatus.APPROXIMATE
        else:
            return self._result(
                PlanStatus.FAILED, f"RRTConnect found no path: {status.asString()}", [], t0_s
            )

        path = pdef.getSolutionPath()
        if self.config.simplify:
            # simplifyMax does a bounded amount of work with no clock, so results stay seeded.
            og.PathSimplifier(self._si).simplifyMax(path)
        states = path.getStates()
        inner = [_pose(s) for s in states[1:-1]]
        if plan_status is PlanStatus.EXACT:
            return self._result(plan_status, "RRTConnect path", [start, *inner, goal], t0_s)
        end = _pose(states[-1])
        gap_m, gap_rad = end.distance_to(goal)
        reason = (
            f"goal not reached within {self.config.time_budget_s} s; the path ends "
            f"{gap_m:.3f} m and {gap_rad:.3f} rad from it"
        )
        return self._result(plan_status, reason, [start, *inner, end], t0_s)

    def _pose_problem(self, pose: BasePose) -> str:
        """Why ``pose`` cannot be a path end, or an empty string."""
        if not _is_finite(pose):
            return "pose is not finite"
        if self._is_free(pose.x_m, pose.y_m, pose.heading_rad):
            return ""
        if self._occupancy.footprint_collides(pose, self._footprint, self.config.clearance_m):
            return "in collision"
        return (
            f"is free but within the planner's safety margin ({self.safety_margin_m:.3f} m beyond "
            f"clearance_m) of an obstacle"
        )

    def _state(self, pose: BasePose) -> ob.State:
        state = self._space.allocState()
        state.setX(pose.x_m)
        state.setY(pose.y_m)
        state.setYaw(pose.heading_rad)
        return state

    def _seed(self) -> None:
        """Seed OMPL so that the planner and simplifier built next sample reproducibly."""
        # setSeed resets OMPL's seed generator even after sampling began, yet logs an error
        # saying it does not; silence that. OMPL ignores a seed of 0, hence the offset.
        level = ou.getLogLevel()
        ou.setLogLevel(ou.LogLevel.LOG_NONE)
        ou.RNG.setSeed(self.seed + 1)
        ou.setLogLevel(level)

    def _result(
        self, status: PlanStatus, reason: str, waypoints: list[BasePose], t0_s: float
    ) -> PlanResult:
        path = self._densify(waypoints)
        length_m = sum(math.hypot(b.x_m - a.x_m, b.y_m - a.y_m) for a, b in pairwise(path))
        return PlanResult(status, reason, path, time.perf_counter() - t0_s, length_m)

    def _densify(self, waypoints: list[BasePose]) -> tuple[BasePose, ...]:
        """Interpolate segments as OMPL does (linear x, y; shortest heading) at the config step."""
        if not waypoints:
            return ()
        step_m = self.config.interpolation_step_m
        dense = [waypoints[0]]
        for a, b in pairwise(waypoints):
            dx_m, dy_m = b.x_m - a.x_m, b.y_m - a.y_m
            dh_rad = _heading_delta_rad(a.heading_rad, b.heading_rad)
            n = math.ceil((math.hypot(dx_m, dy_m) + abs(dh_rad) * self._reach_m) / step_m)
            for i in range(1, n):
                t = i / n
                heading_rad = wrap_angle(a.heading_rad + t * dh_rad)
                dense.append(BasePose(a.x_m + t * dx_m, a.y_m + t * dy_m, heading_rad))
            if n:
                dense.append(b)
        return tuple(dense)


def _circle_tree(footprint: Footprint, leaf_side_m: float, slack_m: float) -> _Node:
    """Circle cover of ``footprint``, each node's circle split into its two halves' circles."""
    centres, radius_m = footprint.cover_circles(1)
    longest_m = max(footprint.x_max_m - footprint.x_min_m, footprint.y_max_m - footprint.y_min_m)
    children: tuple = ()
    if longest_m > leaf_side_m:
        children = tuple(_circle_tree(h, leaf_side_m, slack_m) for h in _halves(footprint))
    return float(centres[0, 0]), float(centres[0, 1]), radius_m + slack_m, children


def _halves(footprint: Footprint) -> tuple[Footprint, Footprint]:
    """Split a rectangle across its longer side."""
    f = footprint
    if f.x_max_m - f.x_min_m >= f.y_max_m - f.y_min_m:
        mid = (f.x_min_m + f.x_max_m) / 2.0
        return Footprint(f.x_min_m, mid, f.y_min_m, f.y_max_m), Footprint(
            mid, f.x_max_m, f.y_min_m, f.y_max_m
        )
    mid = (f.y_min_m + f.y_max_m) / 2.0
    return Footprint(f.x_min_m, f.x_max_m, f.y_min_m, mid), Footprint(
        f.x_min_m, f.x_max_m, mid, f.y_max_m
    )


def _max_bulge_m(tree: _Node, footprint: Footprint) -> float:
    """Furthest any leaf circle of ``tree`` (built for ``footprint``) reaches beyond it."""
    _, _, _, children = tree
    if children:
        halves = _halves(footprint)
        return max(_max_bulge_m(c, h) for c, h in zip(children, halves, strict=True))
    _, radius_m = footprint.cover_circles(1)
    short_m = min(footprint.x_max_m - footprint.x_min_m, footprint.y_max_m - footprint.y_min_m)
    return radius_m - short_m / 2.0


def _distance_field_check(
    occupancy: OccupancyMap, tree: _Node
) -> Callable[[float, float, float], bool]:
    """A pure-Python state check: descend the circle tree only where a circle is not clear."""
    field_m = occupancy.distance_field_m.ravel().tolist()  # list indexing beats numpy per item
    rows, cols = occupancy.shape
    x0_m, y0_m = occupancy.origin_xy_m
    inv_res = 1.0 / occupancy.resolution_m
    cos, sin, floor = math.cos, math.sin, math.floor

    def is_free(x_m: float, y_m: float, heading_rad: float) -> bool:
        c, s = cos(heading_rad), sin(heading_rad)
        pending = [tree]
        while pending:
            cx_m, cy_m, needed_m, children = pending.pop()
            col = floor((x_m + c * cx_m - s * cy_m - x0_m) * inv_res)
            row = floor((y_m + s * cx_m + c * cy_m - y0_m) * inv_res)
            if not (0 <= row < rows and 0 <= col < cols):
                return False  # part of the footprint is off the map, which counts as occupied
            if field_m[row * cols + col] > needed_m:
                continue
            if not children:
                return False
            pending.extend(children)
        return True

    return is_free


def _pose(state: ob.State) -> BasePose:
    return BasePose(state.getX(), state.getY(), wrap_angle(state.getYaw()))


def _is_finite(pose: BasePose) -> bool:
    return all(math.isfinite(v) for v in (pose.x_m, pose.y_m, pose.heading_rad))


def _wrapped(pose: BasePose) -> BasePose:
    """``pose`` with its heading in [-pi, pi), untouched (same floats) when already there."""
    if -math.pi <= pose.heading_rad < math.pi or not _is_finite(pose):
        return pose
    return BasePose(pose.x_m, pose.y_m, wrap_angle(pose.heading_rad))


def _heading_delta_rad(from_rad: float, to_rad: float) -> float:
    """Signed shortest turn, resolving a half turn the way OMPL's SO(2) interpolation does."""
    diff = to_rad - from_rad
    if abs(diff) <= math.pi:
        return diff
    return diff - 2.0 * math.pi if diff > 0.0 else diff + 2.0 * math.pi
