"""Typed settings of every placer, registered under its ``type``: what a scenario's ``placer:`` loads.

``placer: {type: moflo, euler_steps: 1, goal_rule: backoff}`` becomes a :class:`MoFloSettings`;
each settings class lists its fields and their ranges, knows its shipped checkpoint and gives the
keyword arguments its placer is built with (:meth:`PlacerSettings.placer_kwargs`). The scenario
loader finds the class by ``type`` in :data:`PLACER_SETTINGS` and reports unknown fields and
values out of range with the file and field. A new placer registers its own settings class with
:func:`moflo.placer.register_placer` (``settings=``); see ``docs/adding_a_placer.md``.

A light module (no torch, no simulator): scenario validation imports it for every command.
``moflo.placer`` imports it, so the registered settings and placers are always the same set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from ovmm.settings import Settings, SettingsError, SettingsRegistry
from ovmm.world.sampler import HEADING_TOLERANCE_RAD

__all__ = ["PLACER_SETTINGS", "PlacerSettings", "SettingsError", "register_settings"]

#: Where the shipped placer checkpoints live.
ARTIFACT_DIR = Path(__file__).resolve().parents[1] / "artifacts" / "moflo"
#: Tasks whose learned placers use the disambiguation checkpoints.
DISAMBIG_TASKS = ("close_drawer_disambig", "close_drawer_disambig_three")
#: Goal rules of the endpoint placers: ``backoff`` (the harness default) and the paper's ``raw``.
GOAL_RULES = ("backoff", "raw")


def _shipped(name: str) -> str | None:
    path = ARTIFACT_DIR / name
    return str(path) if path.is_file() else None


@dataclass(frozen=True)
class PlacerSettings(Settings):
    """Settings every placer has: its ``type`` (the registry name).

    Subclasses add their placer's settings as fields (same names as the placer's keyword
    arguments) and their ranges in ``RANGES`` or ``CHOICES`` (:class:`ovmm.settings.Settings`).
    """

    def placer_kwargs(self, task_name: str) -> dict:
        """Keyword arguments of the placer for an episode of ``task_name`` (every field but ``type``).

        Learned placers' ``checkpoint`` is checked by the scenario loader itself; settings that
        name other files (references, encoders) override :meth:`file_problems`.
        """
        return self.kwargs()


#: Registered settings classes by placer type.
PLACER_SETTINGS = SettingsRegistry("placer", PlacerSettings, default="moflo")
register_settings = PLACER_SETTINGS.register


@dataclass(frozen=True)
class LearnedSettings(PlacerSettings):
    """A placer with trained weights: ``checkpoint`` (unset = the shipped one for the task)."""

    checkpoint: str | None = None
    #: File name of the shipped checkpoint in :data:`ARTIFACT_DIR` (the same for every task).
    SHIPPED: ClassVar[str | None] = None

    def default_checkpoint(self, task_name: str) -> str | None:
        """The shipped checkpoint for a task, or None if none is shipped."""
        return _shipped(self.SHIPPED) if self.SHIPPED else None

    def placer_kwargs(self, task_name: str) -> dict:
        """Settings with the checkpoint resolved (the user's, else the shipped one)."""
        kwargs = super().placer_kwargs(task_name)
        kwargs["checkpoint"] = self.checkpoint or self.default_checkpoint(task_name)
        return kwargs


@dataclass(frozen=True)
class EndpointSettings(LearnedSettings):
    """The endpoint placers' settings (``moflo``, ``velocity_flow``, ``regression``).

    ``goal_rule``: ``backoff`` moves a predicted pose whose footprint collides straight back along
    its own heading to the first free pose (at most ``backoff_max_m``; the nearest free pose when
    that line is blocked); ``raw`` is the paper's rule,
    the prediction as it is. ``repair_m`` > 0: a goal still in collision moves to the nearest free
    pose within that radius, same heading. ``point_subsets``: random point subsets of the ego
    cloud predicted as one batch, the goal their mean endpoint (1 = the paper's single subset; 8 by
    default: one subset's endpoint varies by 5-15 cm laterally with the draw).
    """

    goal_rule: str = "backoff"
    backoff_max_m: float = 0.5
    repair_m: float = 0.0
    point_subsets: int = 8
    RANGES: ClassVar = {"backoff_max_m": (0.0, 2.0), "repair_m": (0.0, 1.0), "point_subsets": (1, 64)}
    CHOICES: ClassVar = {"goal_rule": GOAL_RULES}


@dataclass(frozen=True)
class FlowSettings(EndpointSettings):
    """A flow head's settings: ``euler_steps`` Euler steps at inference (1 in the paper)."""

    euler_steps: int = 1
    RANGES: ClassVar = {**EndpointSettings.RANGES, "euler_steps": (1, 1000)}


@register_settings("moflo")
@dataclass(frozen=True)
class MoFloSettings(FlowSettings):
    """MoFlo: the disambiguation checkpoint for the drawer disambiguation tasks, the main one otherwise."""

    type: str = "moflo"

    def default_checkpoint(self, task_name: str) -> str | None:
        """``moflo_disambig.pt`` or ``moflo.pt``."""
        return _shipped("moflo_disambig.pt" if task_name in DISAMBIG_TASKS else "moflo.pt")


@register_settings("velocity_flow")
@dataclass(frozen=True)
class VelocityFlowSettings(FlowSettings):
    """The velocity-parameterised flow ablation (``velocity_flow.pt``)."""

    type: str = "velocity_flow"
    SHIPPED: ClassVar = "velocity_flow.pt"


@register_settings("regression")
@dataclass(frozen=True)
class RegressionSettings(EndpointSettings):
    """The direct-regression ablation (``regression.pt``)."""

    type: str = "regression"
    SHIPPED: ClassVar = "regression.pt"


@register_settings("n2m")
@dataclass(frozen=True)
class N2MSettings(LearnedSettings):
    """N2M: per-task checkpoints (the three-drawer task, never trained on, uses the two-drawer one).

    ``num_samples`` poses are drawn per decision (100 in N2M).
    """

    type: str = "n2m"
    num_samples: int = 100
    RANGES: ClassVar = {"num_samples": (1, 100_000)}
    FALLBACK: ClassVar[dict[str, str]] = {"close_drawer_disambig_three": "close_drawer_disambig"}

    def default_checkpoint(self, task_name: str) -> str | None:
        """``n2m_<task>.pt``."""
        return _shipped(f"n2m_{self.FALLBACK.get(task_name, task_name)}.pt")


@register_settings("score_only")
@dataclass(frozen=True)
class ScoreOnlySettings(LearnedSettings):
    """The score-only ablation (``score_only.pt``): ``num_candidates`` sampler candidates ranked."""

    type: str = "score_only"
    num_candidates: int = 256
    RANGES: ClassVar = {"num_candidates": (1, 100_000)}
    SHIPPED: ClassVar = "score_only.pt"


@register_settings("oracle")
@dataclass(frozen=True)
class OracleSettings(PlacerSettings):
    """The task's oracle pose: nothing to set."""

    type: str = "oracle"


@register_settings("random")
@dataclass(frozen=True)
class RandomSettings(PlacerSettings):
    """Uniform in a ``box_half_m`` box around the oracle, heading within ``heading_half_rad``."""

    type: str = "random"
    box_half_m: float = 0.20
    heading_half_rad: float = HEADING_TOLERANCE_RAD
    RANGES: ClassVar = {"box_half_m": (0.0, 5.0), "heading_half_rad": (0.0, math.pi)}


@register_settings("reachability")
@dataclass(frozen=True)
class ReachabilitySettings(PlacerSettings):
    """The analytic reachability baseline (see :class:`moflo.placer.ReachabilityPlacer`)."""

    type: str = "reachability"
    num_candidates: int = 256
    standoff_range_m: tuple[float, float] = (0.30, 0.85)
    best_reach_m: float | None = None
    reach_sigma_m: float = 0.15
    bearing_sigma_rad: float = math.radians(30.0)
    RANGES: ClassVar = {"num_candidates": (1, 100_000), "standoff_range_m": (0.0, 5.0),
                        "best_reach_m": (0.0, 5.0), "reach_sigma_m": (1e-3, 5.0),
                        "bearing_sigma_rad": (1e-3, math.pi)}


#: Optimisers of the ``mobipi`` search: optuna's TPE and GP samplers, or none (random candidates only).
MOBIPI_SAMPLERS = ("tpe", "gp", "random")
#: Where the ``mobipi`` placer's reference frames are shipped.
MOBIPI_REFERENCES = ARTIFACT_DIR.parent / "mobipi" / "references.npz"


@register_settings("mobipi")
@dataclass(frozen=True)
class MobiPiSettings(PlacerSettings):
    """Mobi-π's search over rendered candidate poses (see :mod:`moflo.mobipi`).

    ``n_initial`` random collision-free candidates, then ``n_optimised`` proposed by the
    ``sampler`` (Bayesian optimisation) ``batch_size`` at a time; the paper's budget is 2 500 +
    500. ``visibility_weight`` weighs the target-kind visibility term against the feature
    similarity (mean of the ``top_k`` best cosines to the reference frames). ``references``
    (unset: the shipped frames) and ``retriever_weights`` (the image tower; unset: the shipped
    learned retriever) name files. ``time_budget_s`` stops a search early (the best so far wins).
    """

    type: str = "mobipi"
    n_initial: int = 2500
    n_optimised: int = 500
    batch_size: int = 20
    sampler: str = "tpe"
    visibility_weight: float = 0.5
    top_k: int = 3
    references: str | None = None
    retriever_weights: str | None = None
    time_budget_s: float | None = None
    RANGES: ClassVar = {"n_initial": (1, 1_000_000), "n_optimised": (0, 1_000_000), "batch_size": (1, 1000),
                        "visibility_weight": (0.0, 10.0), "top_k": (1, 1000), "time_budget_s": (0.0, None)}
    CHOICES: ClassVar = {"sampler": MOBIPI_SAMPLERS}

    def file_problems(self) -> dict[str, str]:
        """A missing or wrong references file or image tower, by field."""
        out = {}
        for name, value in (("references", self.references), ("retriever_weights", self.retriever_weights)):
            if value is not None and not Path(value).expanduser().is_file():
                out[name] = f"no such file {value!r} (leave it unset for the shipped one)"
        if "references" not in out and self.references is not None:
            import zipfile

            try:
                with zipfile.ZipFile(Path(self.references).expanduser()) as z:
                    if "format.npy" not in z.namelist():
                        out["references"] = (f"{self.references!r} is not a mobipi references file "
                                             "(no format entry; make one with `ovmm data mobipi`)")
            except zipfile.BadZipFile:
                out["references"] = (f"{self.references!r} is not an .npz file of reference frames "
                                     "(make one with `ovmm data mobipi`)")
        if "retriever_weights" not in out and self.retriever_weights is not None:
            from nav.learned import CHECKPOINT_FORMAT
            from ovmm.safe_load import checkpoint_file_problem

            _, problem = checkpoint_file_problem(
                self.retriever_weights, CHECKPOINT_FORMAT, "learned-retriever",
                missing=" (leave it unset for the shipped one)")
            if problem:
                out["retriever_weights"] = problem
        return out


def endpoint_types() -> tuple[str, ...]:
    """Registered placer types whose settings are :class:`EndpointSettings` (one predicted endpoint)."""
    return tuple(sorted(n for n, cls in PLACER_SETTINGS.items() if issubclass(cls, EndpointSettings)))
