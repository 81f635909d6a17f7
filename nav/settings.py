"""Typed settings of the navigation stage's components, registered under their ``type``.

What a scenario's ``navigator:``, ``planner:`` and ``follower:`` sections load
(:mod:`ovmm.settings`): ``navigator: {type: learned, weights: my.pt}`` becomes a
:class:`LearnedNavigatorSettings`. The field names are the ones the component reads; a new
retriever, planner or follower registers its settings class with its ``register_*`` decorator
(``settings=``), or gets one with its base's fields only.

A light module (no torch, no simulator, no OMPL): scenario validation imports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from ovmm.settings import Settings, SettingsRegistry

#: Postures of the arm on a memory's tour (``ovmm.world.env.ARM_POSTURES``; a test keeps them equal).
MEMORY_ARM_POSTURES = ("home", "stowed")
#: What the semantic navigator asks of a view for a sided instruction (SemanticNavigatorSettings).
SIDE_RULES = ("largest", "rank")


# -- navigator ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NavigatorSettings(Settings):
    """A navigator: ``type`` is a retrieval backend (``nav.retrieval.RETRIEVERS``) or ``none``."""


@dataclass(frozen=True)
class NoNavigatorSettings(NavigatorSettings):
    """``none``: the episode starts where it starts; no memory, nothing to set."""

    type: str = "none"


@dataclass(frozen=True)
class MemoryNavigatorSettings(NavigatorSettings):
    """Image retrieval over an egocentric view memory toured on a grid.

    ``memory_spacing_m`` is the tour grid's spacing, ``memory_headings`` the headings rendered at
    each grid point, ``memory_arm`` the arm's posture on the tour (``stowed``: out of view;
    ``home``: as the policy starts), ``memory_antialias`` whether the tour's colour frames are
    multisampled as the episode's are (off: about 1.7x faster tours; depth and segmentation are
    the same bits, the RGB differs along edges).
    """

    memory_spacing_m: float = 0.5
    memory_headings: int = 8
    memory_arm: str = "stowed"
    memory_antialias: bool = False
    RANGES: ClassVar = {"memory_spacing_m": (0.1, 2.0), "memory_headings": (1, 36)}
    CHOICES: ClassVar = {"memory_arm": MEMORY_ARM_POSTURES}


@dataclass(frozen=True)
class SemanticNavigatorSettings(MemoryNavigatorSettings):
    """``semantic``: ground-truth segmentation and depth, the upper bound (nav.retrieval).

    ``oblique_weight`` lowers the score of a view that sees the target from the side: its
    visibility is scaled by ``1 - oblique_weight * (1 - cos a)``, ``a`` the angle between the
    view's heading and the heading that faces the fixture (never below the back-view scale).
    0 is the rule before session 12, where an open cabinet door's leaf, seen face-on from the
    side, won over the views in front of the cabinet.

    ``side_rule`` is what a view must show for an instruction that names one of several
    instances by side ("the middle drawer"): ``largest``, the named instance covers more of the
    image than every other candidate (the view brings the robot to it); ``rank``, the rule before
    session 13, it holds its place among the candidates the view shows (for "middle": a
    neighbour on either side), so views of all three drawers won, where the middle one is small.
    """

    type: str = "semantic"
    oblique_weight: float = 0.75
    side_rule: str = "largest"
    RANGES: ClassVar = {**MemoryNavigatorSettings.RANGES, "oblique_weight": (0.0, 1.0)}
    CHOICES: ClassVar = {**MemoryNavigatorSettings.CHOICES, "side_rule": SIDE_RULES}


@dataclass(frozen=True)
class LearnedNavigatorSettings(MemoryNavigatorSettings):
    """``learned``: pixels and text only; ``weights`` a retriever checkpoint (unset: the shipped one).

    ``front_weight`` is the front-view rule (``nav.learned.LearnedRetriever``): a view's cosine
    is scaled by the semantic backend's oblique scale to that power, the direction that faces
    what the view looks at estimated from its depth and the static map (no segmentation). 0: off.
    """

    type: str = "learned"
    weights: str | None = None
    front_weight: float = 0.0
    RANGES: ClassVar = {**MemoryNavigatorSettings.RANGES, "front_weight": (0.0, 2.0)}

    def file_problems(self) -> dict[str, str]:
        """A missing or wrong retriever checkpoint."""
        if self.weights is None:
            return {}
        from nav.learned import CHECKPOINT_FORMAT
        from ovmm.safe_load import checkpoint_file_problem

        _, problem = checkpoint_file_problem(self.weights, CHECKPOINT_FORMAT, "learned-retriever")
        return {"weights": problem} if problem else {}


@dataclass(frozen=True)
class ClipNavigatorSettings(MemoryNavigatorSettings):
    """``clip``: an open_clip model the user brings (``clip_weights``, a local file)."""

    type: str = "clip"
    clip_weights: str | None = None

    def file_problems(self) -> dict[str, str]:
        """A missing file, or one that is not an open_clip state dict."""
        if self.clip_weights is None:
            return {}
        from ovmm.safe_load import checkpoint_file_problem

        blob, problem = checkpoint_file_problem(self.clip_weights, missing="")
        if problem:
            return {"clip_weights": problem}
        state = blob.get("state_dict", blob) if isinstance(blob, dict) else None
        keys = set(state) if isinstance(state, dict) else set()
        if not any(k.endswith("positional_embedding") for k in keys):
            return {"clip_weights": f"{self.clip_weights!r} is not an open_clip model's state dict "
                                    "(no positional_embedding)"}
        return {}


#: Navigator settings by type (every retriever backend, and ``none``).
NAVIGATOR_SETTINGS = SettingsRegistry("navigator", NavigatorSettings, default="learned")
NAVIGATOR_SETTINGS.register("none", NoNavigatorSettings)
NAVIGATOR_SETTINGS.register("semantic", SemanticNavigatorSettings)
NAVIGATOR_SETTINGS.register("learned", LearnedNavigatorSettings)
NAVIGATOR_SETTINGS.register("clip", ClipNavigatorSettings)


# -- planner --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannerSettings(Settings):
    """A base path planner: every planner keeps the footprint ``clearance_m`` off obstacles."""

    clearance_m: float = 0.05
    RANGES: ClassVar = {"clearance_m": (0.0, 0.5)}


@dataclass(frozen=True)
class OmplPlannerSettings(PlannerSettings):
    """OMPL RRTConnect in SE(2) (:class:`nav.planner.OmplRRTConnectPlanner`).

    Attributes:
        clearance_m: Margin the footprint is grown by on every side before collision checks.
        time_budget_s: Wall-clock limit for the search; an unreachable goal costs about this.
        simplify: Shorten and smooth the raw RRTConnect path with OMPL's path simplifier.
        interpolation_step_m: No point of the grown footprint moves further than this between
            consecutive poses of the returned path.
    """

    type: str = "ompl_rrtconnect"
    time_budget_s: float = 1.0
    simplify: bool = True
    interpolation_step_m: float = 0.02
    RANGES: ClassVar = {**PlannerSettings.RANGES, "time_budget_s": (0.01, 60.0),
                        "interpolation_step_m": (1e-4, 1.0)}


#: Planner settings by type.
PLANNER_SETTINGS = SettingsRegistry("planner", PlannerSettings, default="ompl_rrtconnect")
PLANNER_SETTINGS.register("ompl_rrtconnect", OmplPlannerSettings)


# -- follower -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FollowerSettings(Settings):
    """A path follower: drives the simulated base along a planned path."""


@dataclass(frozen=True)
class TeleportFollowerSettings(FollowerSettings):
    """``teleport``: sets the base to the goal exactly; nothing to set."""

    type: str = "teleport"


@dataclass(frozen=True)
class PoseTrackingFollowerSettings(FollowerSettings):
    """``pose_tracking`` (:class:`nav.follower.PoseTrackingFollower`).

    Attributes:
        tolerance_m: Final position error (base pivot) accepted as reached.
        tolerance_rad: Final heading error accepted as reached.
        timeout_s: Simulated time after which driving stops with status ``timeout``.
        max_speed_mps: Translational speed limit.
        max_yaw_rate_radps: Yaw rate limit.
        max_accel_mps2: Translational acceleration limit (world frame).
        max_yaw_accel_radps2: Yaw acceleration limit.
        lookahead_m: How far ahead of the robot's progress the tracked carrot is, in metres at
            full speed (an equivalent rotation counts the same).
        gain_per_s: Proportional gain of the final approach; the remaining error decays at
            about this rate once speed and acceleration limits no longer bind.
        stop_on_contact: End with status ``collision`` at the first robot-kitchen contact;
            otherwise contacts are only recorded.
    """

    type: str = "pose_tracking"
    tolerance_m: float = 0.02
    tolerance_rad: float = math.radians(2.0)
    timeout_s: float = 30.0
    max_speed_mps: float = 0.5
    max_yaw_rate_radps: float = 1.0
    max_accel_mps2: float = 1.0
    max_yaw_accel_radps2: float = 2.0
    lookahead_m: float = 0.1
    gain_per_s: float = 3.0
    stop_on_contact: bool = False
    RANGES: ClassVar = {"tolerance_m": (0.001, 0.5), "tolerance_rad": (0.001, math.pi),
                        "timeout_s": (0.0, 600.0), "max_speed_mps": (1e-3, None),
                        "max_yaw_rate_radps": (1e-3, None), "max_accel_mps2": (1e-3, None),
                        "max_yaw_accel_radps2": (1e-3, None), "lookahead_m": (1e-3, None),
                        "gain_per_s": (1e-3, None)}


#: Follower settings by type.
FOLLOWER_SETTINGS = SettingsRegistry("follower", FollowerSettings, default="pose_tracking")
FOLLOWER_SETTINGS.register("teleport", TeleportFollowerSettings)
FOLLOWER_SETTINGS.register("pose_tracking", PoseTrackingFollowerSettings)
