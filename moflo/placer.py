"""Base placers behind one interface and one registry: MoFlo, its head ablations and the baselines.

``placer.place(observation, instruction, current_pose, context) -> Placement``: ``observation``
is the ego :class:`~ovmm.world.camera.EgoFrame` at the current pose, ``instruction`` the parsed
manipulation instruction, ``current_pose`` the robot's :class:`~ovmm.world.geometry.BasePose`
and ``context`` a :class:`PlacementContext`. Build placers by name with :func:`make_placer`.

What each placer reads from the context (``PRIVILEGED`` on each class lists the privileged part):

==================  ===========================================================================
``oracle``          task name, target fixture and role: the task's oracle pose (the upper bound).
``random``          the oracle pose (privileged): uniform in a +-20 cm box around it, +-60 deg.
``reachability``    the target fixture (privileged), occupancy map, footprint; no instruction.
``moflo``           nothing: observation, instruction and the current pose only.
``velocity_flow``   as ``moflo``.
``regression``      as ``moflo``.
``n2m``             task name (picks the per-task checkpoint), occupancy map and footprint
                    (collision check of its samples); no instruction.
``score_only``      target fixture (privileged: where the layout-aware sampler draws
                    candidates), occupancy map, footprint.
``mobipi``          the scene renderer (privileged: it stands in for a 3DGS reconstruction),
                    task name (its reference frames, the kinds it may act on), scene id,
                    occupancy map, footprint; no instruction (:mod:`moflo.mobipi`).
==================  ===========================================================================

Learned placers load a :func:`~moflo.checkpoint.load_pose_model` checkpoint from the ``checkpoint``
setting and refuse to run without one. Their models work in the robot-centric frame of the
current pose (:class:`~moflo.pose.RelativePoseCodec`): the ego cloud is back-projected in the
base frame at ``current_pose``, the query ``x0`` is the origin ``(0, 0, 1, 0)``, and outputs and
candidates are decoded to / encoded from the world through ``current_pose``.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from moflo.checkpoint import load_pose_model
from moflo.config import TextConfig
from moflo.model import ObservationTokens, PoseModel, encode_observation
from moflo.pose import ORIGIN, RelativePoseCodec
from moflo.settings import GOAL_RULES, PLACER_SETTINGS, PlacerSettings
from moflo.text import make_text_encoder
from ovmm.world.camera import EgoFrame
from ovmm.world.geometry import BasePose, wrap_angles
from ovmm.world.kitchen import FixtureSpec, Kitchen
from ovmm.world.occupancy import Footprint, OccupancyMap
from ovmm.world.sampler import (
    HEADING_TOLERANCE_RAD,
    collision_free,
    fixture_frame,
    layout_aware_candidates,
    nearest_free_pose,
    poses_in_front,
)
from ovmm.world.tasks import TASKS

PLACERS: dict[str, type[Placer]] = {}


def sampled_cloud(frame: EgoFrame, num_points: int, rng: np.random.Generator,
                  max_depth_m: float = 6.0) -> np.ndarray:
    """``prepare_points(backproject(frame), num_points, rng)``, back-projecting only the drawn pixels.

    Same pixels (the draw is over the valid pixels in the same row-major order), same arithmetic
    as :func:`ovmm.world.camera.backproject`, so the same (num_points, 6) float32 subset, for a
    fraction of the cost (2048 of ~50 000 pixels).
    """
    depth = frame.depth_m
    valid = np.flatnonzero(np.isfinite(depth) & (depth > 0) & (depth <= max_depth_m))
    if len(valid) == 0:
        raise ValueError("the observation has no valid depth pixels: cannot encode an empty cloud")
    pick = valid[rng.choice(len(valid), num_points, replace=len(valid) < num_points)]
    vs, us = np.divmod(pick, depth.shape[1])
    fx, fy, cx, cy = frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2]
    z = depth.ravel()[pick].astype(np.float64)
    pts_cam = np.stack([(us + 0.5 - cx) / fx * z, -(vs + 0.5 - cy) / fy * z, -z, np.ones_like(z)])
    pts_base = (frame.T_base_camera @ pts_cam)[:3].T.astype(np.float32)
    colours = (frame.rgb.reshape(-1, 3)[pick].astype(np.float64) / 255.0).astype(np.float32)
    return np.concatenate([pts_base, colours], axis=1)


def register_placer(name: str, settings: type[PlacerSettings] | None = None):
    """Class decorator adding a placer to :data:`PLACERS` under ``name``, with its settings class.

    ``settings`` (a frozen dataclass subclassing :class:`~moflo.settings.PlacerSettings` whose
    fields are the placer's keyword arguments) is what a scenario's ``placer: {type: name, ...}``
    loads; without one, a placer whose settings are not registered yet gets a settings class with
    no fields (only ``type``). The built-in placers' settings live in :mod:`moflo.settings`.
    """

    def wrap_cls(cls):
        if name in PLACERS:
            raise ValueError(f"placer {name!r} registered twice")
        PLACER_SETTINGS.register_component(name, cls, settings)
        cls.name = name
        PLACERS[name] = cls
        return cls

    return wrap_cls


def make_placer(name: str, **cfg) -> Placer:
    """Instantiate a registered placer with its settings; an unknown name lists the known ones."""
    if name not in PLACERS:
        raise ValueError(f"unknown placer {name!r}; known placers: {sorted(PLACERS)}")
    return PLACERS[name](**cfg)


@dataclass(frozen=True)
class PlacementContext:
    """What a placer may use beside the observation and instruction (see the module table).

    Attributes:
        kitchen: The kitchen (bounds, fixtures).
        task_name: Registered task name.
        target_fixture: Name of the task's target fixture (privileged).
        target_role: The target's joint/site role (oracle stand-off offsets depend on it).
        occupancy: Occupancy map; defaults to the kitchen's static map.
        footprint: Robot footprint; defaults to ``ovmm.world.env.ROBOT_FOOTPRINT``.
        episode_seed: When set, a placer's randomness is seeded by (its seed, this), so one
            episode gets the same placement whatever ran before.
        site_xy_m: World position of the manipulation site (handle, button, knob, lever) in the
            scene's current state (privileged); an open drawer's handle stands out of the counter.
        views: Renders ego frames from other base poses of the scene as captured, leaving the
            simulator as it was (``render(poses) -> list[EgoFrame]``, e.g. an
            :class:`~ovmm.world.env.OvmmKitchen`'s :class:`~ovmm.world.views.SceneViews`);
            privileged: it stands in for a reconstruction of the scene.
        scene_id: Names the scene (layout, style, which fixtures stand open), the same for every
            episode of that scene whatever its instruction.
    """

    kitchen: Kitchen
    task_name: str = ""
    target_fixture: str = ""
    target_role: str = ""
    occupancy: OccupancyMap | None = None
    footprint: Footprint | None = None
    episode_seed: int | None = None
    site_xy_m: tuple[float, float] | None = None
    views: object = None
    scene_id: str = ""

    @property
    def occupancy_map(self) -> OccupancyMap:
        """The occupancy map to check placements against."""
        return self.occupancy if self.occupancy is not None else self.kitchen.occupancy

    @property
    def robot_footprint(self) -> Footprint:
        """The robot footprint to check placements with."""
        if self.footprint is not None:
            return self.footprint
        from ovmm.world.env import ROBOT_FOOTPRINT  # robosuite import: only when needed

        return ROBOT_FOOTPRINT

    def fixture(self) -> FixtureSpec:
        """The target fixture; a context without one is an error naming the setting."""
        if not self.target_fixture:
            raise ValueError("this placer needs PlacementContext.target_fixture")
        return self.kitchen.fixture(self.target_fixture)

    def oracle_pose(self) -> BasePose:
        """The task's oracle pose for the target fixture."""
        if self.task_name not in TASKS:
            raise ValueError(f"unknown task {self.task_name!r}; valid tasks: {sorted(TASKS)}")
        return TASKS[self.task_name](self.kitchen).oracle_pose(self.fixture(), self.target_role)


@dataclass
class Placement:
    """A placer's answer.

    Attributes:
        pose: Target base pose (world frame, heading wrapped).
        placer: Name of the placer.
        samples_xyh: Candidate or sampled poses it considered, N x 3 world ``[x_m, y_m, heading_rad]``.
        scores: One score per sample (its meaning is the placer's: likelihood, probability, ...).
        timings_ms: Wall time of its stages in milliseconds.
        info: Anything else it reports.
    """

    pose: BasePose
    placer: str
    samples_xyh: np.ndarray | None = None
    scores: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


class Placer(ABC):
    """Base class of every placer.

    Args:
        seed: Seed of the placer's randomness.
    """

    name: ClassVar[str]
    #: Context fields this placer uses that a deployed robot would not know.
    PRIVILEGED: ClassVar[tuple[str, ...]] = ()

    def __init__(self, seed: int = 0):
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def rng(self, context: PlacementContext) -> np.random.Generator:
        """This call's generator: per episode when the context has a seed, else the running one."""
        if context.episode_seed is None:
            return self._rng
        return np.random.default_rng([self.seed, context.episode_seed])

    @abstractmethod
    def place(self, observation: EgoFrame, instruction: str, current_pose: BasePose,
              context: PlacementContext) -> Placement:
        """Choose a target base pose."""


@register_placer("oracle")
class OraclePlacer(Placer):
    """The task's oracle pose for the target fixture: the upper bound by definition."""

    PRIVILEGED = ("task_name", "target_fixture", "target_role")

    def place(self, observation, instruction, current_pose, context):
        """Return the oracle pose."""
        return Placement(context.oracle_pose(), self.name)


@register_placer("random")
class RandomPlacer(Placer):
    """Uniform in a box around the oracle (in the oracle's own frame), heading within a spread.

    Args:
        seed: Seed.
        box_half_m: Half side of the position box (0.20 m in the paper).
        heading_half_rad: Half range of the heading offset (60 deg in the paper).
    """

    PRIVILEGED = ("task_name", "target_fixture", "target_role")

    def __init__(self, seed: int = 0, box_half_m: float = 0.20,
                 heading_half_rad: float = HEADING_TOLERANCE_RAD):
        super().__init__(seed)
        self.box_half_m = box_half_m
        self.heading_half_rad = heading_half_rad

    def place(self, observation, instruction, current_pose, context):
        """Draw one pose."""
        rng = self.rng(context)
        oracle = context.oracle_pose()
        dx, dy = rng.uniform(-self.box_half_m, self.box_half_m, 2)
        x, y = oracle.to_world(np.array([[dx, dy]]))[0]
        h = oracle.heading_rad + rng.uniform(-self.heading_half_rad, self.heading_half_rad)
        return Placement(BasePose.from_array([x, y, h]), self.name, info={"oracle": oracle.to_dict()})


@register_placer("reachability")
class ReachabilityPlacer(Placer):
    """Analytic inverse-reachability stand-in: instruction-agnostic, in front of the manipulation site.

    Candidates stand 0.30-0.85 m back from the manipulation site (``context.site_xy_m``: the
    handle, button, knob or lever where it is now, so an open drawer's handle counts; without it,
    the centre of the fixture's front face), laterally within the fixture's width, heading within
    +-60 deg of facing, and collision-free with the footprint. Each gets the reachability score

        ``exp(-((r - r_best) / sigma_r)^2 / 2) * exp(-(bearing / sigma_bearing)^2 / 2)``

    with ``r`` the horizontal distance from the base's yaw pivot to the site and ``bearing`` the
    site's angle off the robot's forward axis (the arm works best straight ahead at a mid
    reach); the highest score wins.

    Args:
        seed: Seed of the candidate draw.
        num_candidates: Candidates drawn per call.
        standoff_range_m: Band of distances back from the front face.
        best_reach_m: ``r_best``, the middle of the band by default.
        reach_sigma_m: ``sigma_r``.
        bearing_sigma_rad: ``sigma_bearing``.
    """

    PRIVILEGED = ("target_fixture", "site_xy_m")

    def __init__(self, seed: int = 0, num_candidates: int = 256,
                 standoff_range_m: tuple[float, float] = (0.30, 0.85),
                 best_reach_m: float | None = None, reach_sigma_m: float = 0.15,
                 bearing_sigma_rad: float = math.radians(30.0)):
        super().__init__(seed)
        self.num_candidates = num_candidates
        self.standoff_range_m = standoff_range_m
        self.best_reach_m = best_reach_m if best_reach_m is not None else sum(standoff_range_m) / 2
        self.reach_sigma_m = reach_sigma_m
        self.bearing_sigma_rad = bearing_sigma_rad

    def score(self, poses_xyh: np.ndarray, site_xy_m: np.ndarray) -> np.ndarray:
        """Reachability score of N x 3 poses for a site at ``site_xy_m``."""
        d = site_xy_m[None] - poses_xyh[:, :2]
        r = np.hypot(d[:, 0], d[:, 1])
        bearing = wrap_angles(np.arctan2(d[:, 1], d[:, 0]) - poses_xyh[:, 2])
        return (np.exp(-0.5 * ((r - self.best_reach_m) / self.reach_sigma_m) ** 2)
                * np.exp(-0.5 * (bearing / self.bearing_sigma_rad) ** 2))

    def place(self, observation, instruction, current_pose, context):
        """Draw candidates, keep collision-free ones, return the best scored."""
        t0 = time.perf_counter()
        rng = self.rng(context)
        fixture = context.fixture()
        n = self.num_candidates
        half = fixture.width_m / 2
        site = np.asarray(context.site_xy_m if context.site_xy_m is not None else fixture.front_xy_m)
        front, fwd, _ = fixture_frame(fixture)
        site_out_m = max(0.0, float(np.dot(front - site, fwd)))  # how far the site stands proud
        poses = poses_in_front(fixture, site_out_m + rng.uniform(*self.standoff_range_m, n),
                               rng.uniform(-half, half, n),
                               rng.uniform(-HEADING_TOLERANCE_RAD, HEADING_TOLERANCE_RAD, n))
        free = collision_free(poses, context.occupancy_map, context.robot_footprint)
        scores = self.score(poses, site)
        pick_from = np.flatnonzero(free) if free.any() else np.arange(n)
        best = pick_from[np.argmax(scores[pick_from])]
        return Placement(BasePose.from_array(poses[best]), self.name, samples_xyh=poses, scores=scores,
                         timings_ms={"total": 1e3 * (time.perf_counter() - t0)},
                         info={"collision_free": bool(free[best]), "num_free": int(free.sum())})


@lru_cache(maxsize=4)
def _shared_text_encoder(config: TextConfig, clip_weights_path: str | None, device: str):
    """One text encoder per (config, weights, device): loading one takes seconds."""
    return make_text_encoder(config, clip_weights_path, device)


class LearnedPlacer(Placer):
    """A placer backed by a trained :class:`~moflo.model.PoseModel` checkpoint.

    Args:
        checkpoint: The ``checkpoint`` setting: a checkpoint path, or for per-task placers a
            mapping task name -> path. Required.
        seed: Seed of the point subset and any sampling.
        device: Torch device.
        clip_weights_path: The ``clip_weights_path`` setting, for checkpoints with a CLIP text encoder.
        text_encoder: An already-built text encoder to share (otherwise one is loaded per config).
    """

    HEAD_KIND: ClassVar[str]
    #: Point subsets of the observation encoded as one batch (the endpoint placers may set more).
    point_subsets: int = 1

    def __init__(self, checkpoint: str | Path | dict[str, str | Path] | None = None, seed: int = 0,
                 device: str = "cpu", clip_weights_path: str | Path | None = None, text_encoder=None):
        super().__init__(seed)
        if not checkpoint:
            raise ValueError(f"placer {self.name!r} is learned and needs trained weights: set "
                             f"checkpoint=<path to a {self.HEAD_KIND!r} pose-model checkpoint> "
                             "(no random weights are used)")
        self.device = device
        self.clip_weights_path = None if clip_weights_path is None else str(clip_weights_path)
        self._text_encoder = text_encoder
        paths = checkpoint if isinstance(checkpoint, dict) else {"": checkpoint}
        self.models = {task: load_pose_model(p, expected_kind=self.HEAD_KIND, device=device)
                       for task, p in paths.items()}

    def model_for(self, context: PlacementContext) -> PoseModel:
        """The model to use (the per-task one when the checkpoint setting maps tasks)."""
        if "" in self.models:
            return self.models[""]
        if context.task_name not in self.models:
            raise ValueError(f"placer {self.name!r} has no checkpoint for task {context.task_name!r}; "
                             f"it has {sorted(self.models)}")
        return self.models[context.task_name]

    def text_encoder(self, model: PoseModel):
        """The text encoder matching a model's config."""
        if self._text_encoder is None:
            return _shared_text_encoder(model.config.text, self.clip_weights_path, self.device)
        return self._text_encoder

    def encode(self, model: PoseModel, observation: EgoFrame, instruction: str, current_pose: BasePose,
               context: PlacementContext, timings: dict[str, float]) -> tuple[ObservationTokens, torch.Tensor,
                                                                             RelativePoseCodec]:
        """Tokens of the observation and instruction, the encoded current pose (the origin), the codec."""
        t0 = time.perf_counter()
        rng = self.rng(context)
        n = model.config.visual.num_points
        cloud = sampled_cloud(observation, n, rng)
        if self.point_subsets > 1:  # the first subset is the single-subset placer's own draw
            cloud = np.stack([cloud, *(sampled_cloud(observation, n, rng)
                                       for _ in range(self.point_subsets - 1))])
        t1 = time.perf_counter()
        text_enc = self.text_encoder(model) if model.config.head.use_language else None
        tokens = encode_observation(model, cloud, instruction, text_enc, timings=timings,
                                    points_prepared=True)
        timings.update(cloud=1e3 * (t1 - t0))
        codec = RelativePoseCodec(current_pose, model.config.head.pose_scale_m)
        x0 = torch.from_numpy(ORIGIN)[None].to(self.device)  # the cloud's own frame: x0 is the origin
        return tokens, x0.expand(tokens.batch_size, -1), codec

    def place(self, observation, instruction, current_pose, context):
        """Encode, run the head, decode."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        model = self.model_for(context)
        tokens, x0, codec = self.encode(model, observation, instruction, current_pose, context, timings)
        t1 = time.perf_counter()
        placement = self.decide(model, tokens, x0, codec, context)
        t2 = time.perf_counter()
        placement.timings_ms.update(timings, head=1e3 * (t2 - t1), total=1e3 * (t2 - t0))
        return placement

    @abstractmethod
    def decide(self, model: PoseModel, tokens: ObservationTokens, x0: torch.Tensor, codec: RelativePoseCodec,
               context: PlacementContext) -> Placement:
        """Turn the model's output into a placement.

        Args:
            model: The model.
            tokens: Conditioning of the observation (taken at ``codec.origin``).
            x0: (1, 4) the encoded current pose, i.e. :data:`~moflo.pose.ORIGIN`.
            codec: The codec of the current pose's frame (decodes outputs to the world).
            context: The placement context.
        """


#: Step of the ``backoff`` rule's search.
BACKOFF_STEP_M = 0.01


class _EndpointPlacer(LearnedPlacer):
    """Flow or regression head: one predicted endpoint.

    Goal rules (``goal_rule``):

    - ``raw`` (the paper's): the endpoint is the goal as it is, in collision or not.
    - ``backoff``: an endpoint whose footprint collides on the occupancy map (with the context's
      footprint, which the harness inflates to the planner's goal clearance) is moved straight
      back along its own heading, in :data:`BACKOFF_STEP_M` steps up to ``backoff_max_m``, to
      the first free pose. The heading and the lateral alignment the policy needs are kept;
      only the stand-off grows. When that whole line is blocked, the nearest free pose within
      ``backoff_max_m`` (same heading). A free endpoint is the goal unchanged.

    ``repair_m`` > 0 then moves a goal still in collision to the nearest free pose within that
    radius, same heading (:func:`~ovmm.world.sampler.nearest_free_pose`); 0 keeps it (the
    planner reports it). N2M's collision check among its samples is the analogue for a
    sampling placer. ``info`` keeps the raw endpoint, whether it was free and how far the goal
    moved.

    Args:
        euler_steps: Euler steps for the flow heads (default: the checkpoint config's, 1 in the paper).
        goal_rule: One of :data:`GOAL_RULES`.
        backoff_max_m: Longest back-off of the ``backoff`` rule.
        repair_m: Radius of the nearest-free-pose repair; 0 = off.
        point_subsets: Random point subsets of the observation, encoded and predicted as one
            batch; the endpoint is their mean (positions, and the heading of the mean cos / sin).
            The first subset is the one a single-subset placer draws.
        **kwargs: :class:`LearnedPlacer` settings.
    """

    def __init__(self, euler_steps: int | None = None, goal_rule: str = "backoff", backoff_max_m: float = 0.5,
                 repair_m: float = 0.0, point_subsets: int = 1, **kwargs):
        if goal_rule not in GOAL_RULES:
            raise ValueError(f"unknown goal_rule {goal_rule!r}; allowed: {list(GOAL_RULES)}")
        if point_subsets < 1:
            raise ValueError(f"point_subsets must be at least 1, got {point_subsets}")
        super().__init__(**kwargs)
        self.point_subsets = point_subsets
        self.euler_steps = euler_steps
        self.goal_rule = goal_rule
        self.backoff_max_m = backoff_max_m
        self.repair_m = repair_m

    def decide(self, model, tokens, x0, codec, context):
        """Predict, decode, apply the goal rule, repair if asked."""
        x1_subsets = model.predict(tokens, x0, self.euler_steps).cpu().numpy()
        x1 = x1_subsets.mean(0)  # heading from the mean (cos, sin): atan2 needs no unit pair
        raw = codec.decode(x1)
        occ, footprint = context.occupancy_map, context.robot_footprint
        raw_free = bool(collision_free(raw.as_array()[None], occ, footprint)[0])
        info = {"encoded": x1.tolist(), "goal_rule": self.goal_rule, "raw_pose": raw.to_dict(),
                "raw_collision_free": raw_free}
        subsets_xyh = None
        if len(x1_subsets) > 1:
            subsets_xyh = codec.decode_xyh(x1_subsets)
            spread = subsets_xyh[:, :2] - subsets_xyh[:, :2].mean(0)
            info["subset_position_sd_m"] = float(np.sqrt((spread ** 2).sum(1).mean()))
        pose, free = raw, raw_free
        if self.goal_rule == "backoff" and not free:
            back_m = np.arange(1, int(round(self.backoff_max_m / BACKOFF_STEP_M)) + 1) * BACKOFF_STEP_M
            xy = raw.to_world(np.column_stack([-back_m, np.zeros_like(back_m)]))
            cands = np.column_stack([xy, np.full(len(back_m), raw.heading_rad)])
            ok = collision_free(cands, occ, footprint)
            if ok.any():
                pose, free = BasePose.from_array(cands[int(np.argmax(ok))]), True
            else:  # blocked behind too (a pose sideways into a counter): the nearest free pose
                nearest = nearest_free_pose(raw, occ, footprint, self.backoff_max_m)[0]
                pose, free = (nearest, True) if nearest is not None else (raw, False)
        if self.repair_m > 0:  # a free goal comes back unchanged (moved 0 m)
            repaired, moved_m = nearest_free_pose(pose, occ, footprint, self.repair_m)
            info["repair_moved_m"] = None if repaired is None else moved_m
            if repaired is not None:  # none free within the radius: the planner reports it
                pose, free = repaired, True
        info["goal_moved_m"] = pose.distance_to(raw)[0]
        info["goal_collision_free"] = free
        return Placement(pose, self.name, samples_xyh=subsets_xyh, info=info)


@register_placer("moflo")
class MoFloPlacer(_EndpointPlacer):
    """MoFlo: x1-prediction flow from the current pose, Euler-integrated (one step by default)."""

    HEAD_KIND = "moflo"


@register_placer("velocity_flow")
class VelocityFlowPlacer(_EndpointPlacer):
    """Ablation: velocity-parameterised conditional flow from the current pose."""

    HEAD_KIND = "velocity_flow"


@register_placer("regression")
class RegressionPlacer(_EndpointPlacer):
    """Ablation: direct regression of the target pose from the current pose."""

    HEAD_KIND = "regression"


def endpoint_placers() -> tuple[str, ...]:
    """Registered placers that predict one endpoint (those ``repair_m`` applies to)."""
    return tuple(sorted(n for n, cls in PLACERS.items() if issubclass(cls, _EndpointPlacer)))


@register_placer("n2m")
class N2MPlacer(LearnedPlacer):
    """N2M: per-task, instruction-agnostic Gaussian mixture over poses, trained by NLL.

    Draws ``num_samples`` poses, ranks them by likelihood and returns the first whose footprint
    is collision-free on the occupancy map (the most likely one, flagged, if none is).

    Args:
        num_samples: Samples per decision (100 in N2M).
        **kwargs: :class:`LearnedPlacer` settings; ``checkpoint`` may map task names to paths.
    """

    HEAD_KIND = "n2m"

    def __init__(self, num_samples: int = 100, **kwargs):
        super().__init__(**kwargs)
        self.num_samples = num_samples

    def decide(self, model, tokens, x0, codec, context):
        """Sample, rank, collision-check."""
        gen = torch.Generator().manual_seed(int(self.rng(context).integers(2**63 - 1)))
        samples, loglik = model.sample_gmm(tokens, x0, self.num_samples, gen)
        order = torch.argsort(loglik[0], descending=True).cpu().numpy()
        poses = codec.decode_xyh(samples[0].cpu().numpy())[order]
        scores = loglik[0].cpu().numpy()[order]
        free = collision_free(poses, context.occupancy_map, context.robot_footprint)
        best = int(np.argmax(free)) if free.any() else 0
        return Placement(BasePose.from_array(poses[best]), self.name, samples_xyh=poses, scores=scores,
                         info={"collision_free": bool(free[best]), "rank": best})


@register_placer("score_only")
class ScoreOnlyPlacer(LearnedPlacer):
    """Ablation: a BCE success scorer ranking candidates of the layout-aware sampler.

    Candidates lie on collision-free floor in front of the target fixture with heading within
    +-60 deg of facing it (:func:`~ovmm.world.sampler.layout_aware_candidates`); the highest
    success probability wins.

    Args:
        num_candidates: Candidates per decision.
        **kwargs: :class:`LearnedPlacer` settings.
    """

    HEAD_KIND = "score_only"
    PRIVILEGED = ("target_fixture",)

    def __init__(self, num_candidates: int = 256, **kwargs):
        super().__init__(**kwargs)
        self.num_candidates = num_candidates

    def decide(self, model, tokens, x0, codec, context):
        """Sample candidates and take the best scored."""
        poses = layout_aware_candidates(context.fixture(), context.occupancy_map, context.robot_footprint,
                                        self.rng(context), self.num_candidates)
        if len(poses) == 0:
            raise RuntimeError(f"no collision-free candidate in front of {context.target_fixture!r}")
        cands = torch.from_numpy(codec.encode_xyh(poses))[None].to(x0.device)
        probs = model.score(tokens, x0, cands)[0].cpu().numpy()
        best = int(np.argmax(probs))
        return Placement(BasePose.from_array(poses[best]), self.name, samples_xyh=poses, scores=probs)


# Registered here so that the placers and their settings (moflo.settings) are always the same set.
from moflo import mobipi as _mobipi  # noqa: E402, F401
