"""Training recipes for the pose models: which runs, on which corpora, with which settings, as data.

A recipe is a YAML file (the shipped one is ``artifacts/moflo/recipe.yaml``, beside the cards)
that ``ovmm train placer --recipe FILE`` runs; the command-line flags of ``ovmm train placer``
build the same :class:`Recipe` in code (:func:`moflo.train.recipe_from_args`), so both go
through one executor (:func:`moflo.train.execute`). A recipe expands (:func:`plan`) into
:class:`RunSpec` s: one per training run, and for a run with ``reflow`` one more per reflow
round, each starting from, and anchored to, the round before and exported under the run's name.

Validated by pydantic: an unknown field, a wrong type or a setting
:class:`~moflo.train_settings.TrainSettings` does not have is an error naming the recipe file and
the field.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from functools import cache
from pathlib import Path
from typing import Any

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from moflo.train_settings import TrainSettings

#: The shipped recipe: every artifact in ``artifacts/moflo`` except Point-BERT's (``moflo.pretrain``).
SHIPPED_RECIPE = Path(__file__).resolve().parents[1] / "artifacts" / "moflo" / "recipe.yaml"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ReflowRecipe(_Strict):
    """Reflow rounds after a run: one value per round for each per-round list (equal lengths)."""

    epochs: list[int] = Field(min_length=1)
    lr: list[float]
    ema: list[float]
    anchor_weight: list[float]
    batch: int = Field(64, ge=1)
    path_points: int = Field(16, ge=1)

    @model_validator(mode="after")
    def _rounds_agree(self) -> ReflowRecipe:
        n = len(self.epochs)
        for name in ("lr", "ema", "anchor_weight"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"reflow.{name} has {len(getattr(self, name))} values for {n} rounds "
                                 "(reflow.epochs); give one per round")
        return self


class RunRecipe(_Strict):
    """One training run.

    Attributes:
        name: Run folder under the recipe's ``runs`` and the exported artifact's name.
        train: Training corpus file, in the recipe's ``data`` folder.
        val: Validation corpus file there.
        init_from: Warm start: the name of an earlier run of this recipe (its ``best.pt``), or a
            pose-model checkpoint file ending in ``.pt`` (a shipped artifact, say).
        settings: :class:`~moflo.train_settings.TrainSettings` fields that differ from their defaults.
        reflow: Reflow rounds after the run (``moflo`` only); the last round is exported.
        export_as: The artifact's name when it is not ``name``: a later run that refines an
            earlier run's model exports in its place (runs export in order, so the last wins).
    """

    name: str
    train: str
    val: str
    init_from: str | None = None
    export_as: str | None = None
    settings: dict[str, Any] = Field(default_factory=dict)
    reflow: ReflowRecipe | None = None

    @field_validator("settings")
    @classmethod
    def _known_settings(cls, value: dict[str, Any]) -> dict[str, Any]:
        known = {f.name for f in fields(TrainSettings)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise ValueError(f"unknown training settings {unknown}; allowed: {sorted(known)}")
        _settings(value)  # the types and ranges TrainSettings declares
        return value


class Recipe(_Strict):
    """A set of runs and where their inputs and outputs live (paths relative to the working folder).

    Attributes:
        config: Model preset (:data:`moflo.config.CONFIGS`).
        source_noise_m: Overrides the preset's ``head.source_noise_m`` (training-only source noise).
        source_noise_rad: Overrides the preset's ``head.source_noise_rad``.
        pointbert: The frozen Point-BERT every run starts from.
        data: Folder of the corpora (``ovmm data placement``).
        runs_dir: Folder of the run folders (logs, ``last.pt``, ``best.pt``).
        artifacts: Where the exported artifacts and cards go.
        rollouts: Rollout files or folders (``ovmm data rollouts``) of every run whose settings
            do not name their own; empty: trained without rollouts (stand-ins).
        runs: The runs, in order; a run's ``init_from`` names an earlier run, or one already
            trained in ``runs_dir``.
    """

    config: str = "cpu_small"
    source_noise_m: float | None = None
    source_noise_rad: float | None = None
    pointbert: str = "artifacts/moflo/pointbert.pt"
    data: str = "runs/moflo_data"
    runs_dir: str = "runs/moflo_train"
    artifacts: str = "artifacts/moflo"
    rollouts: list[str] = Field(default_factory=lambda: ["runs/rollouts"])
    runs: list[RunRecipe] = Field(min_length=1)

    @model_validator(mode="after")
    def _names_are_unique(self) -> Recipe:
        names = [r.name for r in self.runs]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"runs named more than once: {twice}")
        return self


class RecipeError(ValueError):
    """A recipe file that cannot be used; the message names the file and the field."""


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a recipe YAML file."""
    path = Path(path)
    if not path.is_file():
        raise RecipeError(f"no training recipe at {path}")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise RecipeError(f"{path}: not valid YAML ({err})") from None
    try:
        return Recipe.model_validate(raw)
    except ValidationError as err:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or '(top level)'}: {e['msg']}"
                             for e in err.errors())
        raise RecipeError(f"{path}: {problems}") from None


@dataclass(frozen=True)
class RunSpec:
    """One run of a plan: what :func:`moflo.train.train` gets, and the artifact it exports."""

    name: str
    settings: Any  # moflo.train_settings.TrainSettings
    train_file: str
    val_file: str
    init_from: str | None  # a run name of the plan (its best.pt), or None
    export_as: str


@cache
def _settings_adapter() -> TypeAdapter:
    return TypeAdapter(TrainSettings)


def _settings(given: dict[str, Any]):
    """A :class:`~moflo.train_settings.TrainSettings` from its non-default fields, checked by pydantic."""
    return _settings_adapter().validate_python(given)


def plan(recipe: Recipe) -> list[RunSpec]:
    """The runs of a recipe in order, reflow rounds expanded.

    A run's ``settings.rollouts`` are the recipe's unless its settings name their own; they stay
    as given (files or folders) until the run starts (:func:`moflo.train.rollout_files`).
    """
    out = []
    for run in recipe.runs:
        settings = _settings({"rollouts": recipe.rollouts, **run.settings})
        export = run.export_as or run.name
        out.append(RunSpec(run.name, settings, run.train, run.val, run.init_from, export))
        source = run.name
        if run.reflow is not None:
            r = run.reflow
            for k in range(len(r.epochs)):  # round k's teacher is round k - 1's result
                name = f"{run.name}_reflow" if k == 0 else f"{run.name}_reflow{k + 1}"
                round_settings = replace(settings, reflow=True, epochs=r.epochs[k], lr=r.lr[k],
                                         lr_min=r.lr[k] / 100, weight_decay=0.0, batch=r.batch,
                                         reflow_path_points=r.path_points, ema_decay=r.ema[k],
                                         reflow_anchor_weight=r.anchor_weight[k])
                out.append(RunSpec(name, round_settings, run.train, run.val, source, export))
                source = name
    return out
