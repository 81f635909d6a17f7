"""Scenarios: what a run evaluates, loaded from YAML into one frozen dataclass tree.

A scenario names the tasks, layouts, styles, episodes per cell, root seed, instruction pool,
start-pose distribution, and every stage by ``type`` with its settings. Any field can be
overridden with dotted keys (``placer.type=n2m``, ``episodes=5``). Errors name the file, the
field and the allowed values or range; the schema is documented in ``docs/scenario.md``.

Values are checked by pydantic against the dataclasses' field types; each stage section is the
settings class its ``type`` names (:mod:`ovmm.settings`), which checks its own ranges and choices.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields
from functools import cache
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import yaml
from pydantic import TypeAdapter, ValidationError

from manip.settings import BCTransformerSettings, PolicySettings
from moflo.settings import MoFloSettings, PlacerSettings
from nav.settings import (
    FollowerSettings,
    LearnedNavigatorSettings,
    NavigatorSettings,
    OmplPlannerSettings,
    PlannerSettings,
    PoseTrackingFollowerSettings,
)
from ovmm.settings import REGISTRIES, SettingsError
from ovmm.world.layouts import LAYOUTS
from ovmm.world.styles import STYLES
from ovmm.world.tasks import POOLS, TASKS


class ScenarioError(ValueError):
    """A scenario file or override that cannot be used; the message names file and field."""


START_TYPES = ("view_pose", "free_floor")


@dataclass(frozen=True)
class StartConfig:
    """Where each episode's robot starts.

    ``view_pose``: the task's start view (the disambiguation tasks' pose that sees every open
    drawer; other tasks: 1.5 m in front of the target) jittered uniformly by ``jitter_m`` /
    ``jitter_rad``. ``free_floor``: uniform over collision-free floor, any heading.
    """

    type: str = "view_pose"
    jitter_m: float = 0.20
    jitter_rad: float = 0.26


@dataclass(frozen=True)
class PlacementConfig:
    """How many base placements an episode makes before the policy runs.

    ``looks: 1`` is the paper's protocol: one decision, from the ego frame at the view the
    navigator brought the robot to. With ``looks: N`` > 1 the robot drives to each placement
    (planned and followed like the last one), takes a new ego frame there and asks the placer
    again from that pose, N decisions in all. Navigation and manipulation are judged at the
    last placement; the earlier ones are kept in the record (``stages.earlier_looks``). An
    earlier placement the robot cannot reach ends the episode as the last one would.
    """

    looks: int = 1


@dataclass(frozen=True)
class RecordConfig:
    """What each episode keeps on disk."""

    rerun: bool = False
    actions: bool = True


@dataclass(frozen=True)
class UserInstruction:
    """An instruction a user wrote, with the target it names.

    ``target`` is a fixture name of the layout, a side word (``left`` / ``middle`` / ``right``)
    of the disambiguation tasks, or unset when the task has one candidate (or any will do: the
    episode's own draw). Success is judged against that target.
    """

    text: str
    target: str | None = None


@dataclass(frozen=True)
class Scenario:
    """One evaluation: a grid of (task, layout, style) cells, ``episodes`` each."""

    name: str
    tasks: tuple[str, ...]
    layouts: tuple[int, ...]
    styles: tuple[int, ...] = (0,)
    episodes: int = 10
    seed: int = 0
    instruction_pool: str = "train"
    instructions: tuple[UserInstruction, ...] = ()
    start: StartConfig = field(default_factory=StartConfig)
    navigator: NavigatorSettings = field(default_factory=LearnedNavigatorSettings)
    placer: PlacerSettings = field(default_factory=MoFloSettings)
    planner: PlannerSettings = field(default_factory=OmplPlannerSettings)
    follower: FollowerSettings = field(default_factory=PoseTrackingFollowerSettings)
    policy: PolicySettings = field(default_factory=BCTransformerSettings)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    output_dir: str = "runs"

    def to_dict(self) -> dict:
        """Plain-data form (what a run directory stores as ``scenario.json``)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


#: The sections that name a swappable component: each loads the settings class of its ``type``.
STAGE_SECTIONS = ("navigator", "placer", "planner", "follower", "policy")
# Allowed values of the fields that are not a component's (those check themselves).
_CHOICES: dict[str, tuple] = {"start.type": START_TYPES, "instruction_pool": POOLS}
# (minimum, maximum) of numeric fields; None = unbounded.
_RANGES: dict[str, tuple[float | None, float | None]] = {
    "episodes": (1, None), "start.jitter_m": (0.0, 2.0), "start.jitter_rad": (0.0, math.pi),
    "placement.looks": (1, 5),
}


@cache
def _registry(section: str):
    """The settings registry of a stage section (``follower`` -> its :class:`SettingsRegistry`)."""
    hint = get_type_hints(Scenario)[section]
    return REGISTRIES[hint]


def _prepare(value: Any, hint: Any, where: str) -> Any:
    """YAML data shaped for pydantic, which then checks every value's type.

    Stage sections are built by their ``type``, nested sections recursively, and a scalar given
    for a list field becomes a one-item list.
    """
    origin = get_origin(hint)
    if hint in REGISTRIES:  # a stage section: one settings class per type (ovmm.settings)
        registry = REGISTRIES[hint]
        if not isinstance(value, dict):
            raise ScenarioError(f"{where}: expected a mapping with a type, got {value!r}")
        kind = value.get("type", registry.default)
        if not isinstance(kind, str) or kind not in registry:
            raise ScenarioError(f"{where}.type: unknown value {kind!r}; allowed: {sorted(registry)}")
        return _build(registry[kind], {**value, "type": kind}, where,
                      f" for {registry.section} type {kind!r}")
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ScenarioError(f"{where}: expected a mapping of {[f.name for f in fields(hint)]}, "
                                f"got {value!r}")
        return _build(hint, value, where)
    if origin is tuple and get_args(hint)[-1] is Ellipsis:  # a list of any length: one item is a list
        item = get_args(hint)[0]
        values = value if isinstance(value, list | tuple) else [value]
        return [_prepare(v, item, f"{where}[{i}]") for i, v in enumerate(values)]
    return value


#: What a pydantic error type means, said as this loader says it.
_EXPECTED = {"int": "an integer", "float": "a number", "bool": "true or false", "string": "a string",
             "tuple": "a list", "list": "a list", "dict": "a mapping"}


def _message(exc: ValidationError, where: str) -> str:
    """The first error of a pydantic validation, with the field's path and what was expected."""
    err = exc.errors(include_url=False)[0]
    path = where
    for part in err["loc"]:
        path = f"{path}[{part}]" if isinstance(part, int) else (f"{path}.{part}" if path else str(part))
    cause = err.get("ctx", {}).get("error")
    if isinstance(cause, SettingsError):  # a range or a choice the settings class checks itself
        return f"{where}.{cause.field}: {cause.detail}" if where else f"{cause.field}: {cause.detail}"
    if err["type"] == "missing":
        return f"{path}: missing"
    kind = err["type"].split("_")[0]
    if kind in _EXPECTED:
        return f"{path or 'scenario'}: expected {_EXPECTED[kind]}, got {err['input']!r}"
    return f"{path or 'scenario'}: {err['msg']} (got {err.get('input')!r})"


@cache
def _adapter(cls) -> TypeAdapter:
    return TypeAdapter(cls)


def _build(cls, data: dict, where: str, kind: str = ""):
    """A ``cls`` from YAML data, validated by pydantic; unknown and missing fields named here."""
    hints = get_type_hints(cls)
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ScenarioError(f"{where}: unknown field(s) {unknown}{kind}; valid fields: {names}")
    prepared = {}
    for f in fields(cls):
        if f.name in data:
            prepared[f.name] = _prepare(data[f.name], hints[f.name], f"{where}.{f.name}" if where else f.name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(f"{where or 'scenario'}: missing required field {f.name!r}")
    try:
        return _adapter(cls).validate_python(prepared)
    except ValidationError as exc:
        raise ScenarioError(_message(exc, where)) from None
    except SettingsError as exc:
        raise ScenarioError(f"{where}.{exc.field}: {exc.detail}") from None


def _validate(s: Scenario, source: str) -> None:
    def fail(path: str, msg: str):
        raise ScenarioError(f"{source}: {path}: {msg}")

    for path, choices in _CHOICES.items():
        value = _get(s, path)
        if value not in choices:
            fail(path, f"unknown value {value!r}; allowed: {list(choices)}")
    for path, (lo, hi) in _RANGES.items():
        value = _get(s, path)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            fail(path, f"{value!r} is out of range [{lo}, {hi if hi is not None else 'inf'}]")
    if not s.tasks:
        fail("tasks", f"needs at least one task; valid tasks: {sorted(TASKS)}")
    for t in s.tasks:
        if t not in TASKS:
            fail("tasks", f"unknown task {t!r}; valid tasks: {sorted(TASKS)}")
    for layout in s.layouts:
        if layout not in LAYOUTS:
            fail("layouts", f"unknown layout {layout!r}; valid layouts: {sorted(LAYOUTS)}")
    if not s.layouts:
        fail("layouts", f"needs at least one layout; valid layouts: {sorted(LAYOUTS)}")
    for style in s.styles:
        if style not in STYLES:
            fail("styles", f"unknown style {style!r}; valid styles: {sorted(STYLES)}")
    if not s.name:
        fail("name", "must not be empty")
    for i, ins in enumerate(s.instructions):
        if not ins.text.strip():
            fail(f"instructions[{i}].text", "must not be empty")
        if ins.target is not None:
            from ovmm.world.kitchen import build_kitchen
            from ovmm.world.tasks import get_task, resolve_target

            for task_name in s.tasks:
                for layout in s.layouts:
                    try:
                        resolve_target(get_task(task_name, build_kitchen(layout, s.styles[0])), ins.target)
                    except ValueError as exc:
                        fail(f"instructions[{i}].target", f"{exc}")
    for section in STAGE_SECTIONS:  # files a component's settings name (checkpoints, weights)
        for name, problem in getattr(s, section).file_problems().items():
            fail(f"{section}.{name}", problem)
    checkpoint = getattr(s.placer, "checkpoint", None)  # learned placers only
    if checkpoint is not None:
        problem = _placer_checkpoint_problem(checkpoint, s)
        if problem:
            fail("placer.checkpoint", problem)


def _placer_checkpoint_problem(value: str, s: Scenario) -> str | None:
    """What is wrong with the pose-model checkpoint a scenario names, or None.

    Read once here (tensors and plain data only, never unpickled) so that a wrong file is an
    error before any kitchen is built, not minutes into a run.
    """
    from moflo.checkpoint import CHECKPOINT_FORMAT
    from moflo.config import LEGACY_HEAD_KINDS
    from moflo.placer import PLACERS
    from ovmm.safe_load import checkpoint_file_problem

    blob, problem = checkpoint_file_problem(value, CHECKPOINT_FORMAT, "pose-model")
    if problem:
        return problem
    kind = blob.get("config", {}).get("head", {}).get("kind")
    kind = LEGACY_HEAD_KINDS.get(kind, kind)  # checkpoints written before the kinds were renamed
    need = getattr(PLACERS.get(s.placer.type), "HEAD_KIND", None)
    if need is not None and kind != need:
        return f"{value!r} holds a {kind!r} head; placer type {s.placer.type!r} needs a {need!r} head"
    return None


def _get(obj, path: str):
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _apply_override(data: dict, override: str, source: str) -> None:
    if "=" not in override:
        raise ScenarioError(f"{source}: override {override!r} must look like key=value "
                            "(for example placer.type=n2m)")
    key, text = override.split("=", 1)
    value = yaml.safe_load(text) if text else ""
    node = data
    parts = key.strip().split(".")
    valid_top = [f.name for f in fields(Scenario)]
    if parts[0] not in valid_top:
        raise ScenarioError(f"{source}: override {key!r}: unknown field {parts[0]!r}; valid fields: "
                            f"{valid_top}")
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(f"{source}: override {key!r}: {part!r} is not a section")
        node = nxt
    node[parts[-1]] = value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...], source: str) -> dict:
    """Apply ``key=value`` overrides to scenario data (in place; returned).

    An override that changes a stage's ``type`` (``placer.type=n2m``, ``follower.type=teleport``)
    drops the settings the section held for the old type that the new type does not have, so it
    works on any scenario or run; settings given as overrides are kept, so a wrong one is still
    refused.
    """
    before = {sec: _section_type(data, sec) for sec in STAGE_SECTIONS}
    for o in overrides:
        _apply_override(data, o, source)
    for section in STAGE_SECTIONS:
        new_type = _section_type(data, section)
        cls = _registry(section).get(new_type) if isinstance(new_type, str) else None
        if new_type == before[section] or cls is None:
            continue
        names = {f.name for f in fields(cls)}
        given = {o.split("=", 1)[0].strip().split(".", 1)[1] for o in overrides
                 if o.strip().startswith(f"{section}.") and "=" in o}
        data[section] = {k: v for k, v in data[section].items() if k in names or k in given}
    return data


def _section_type(data: dict, section: str):
    value = data.get(section)
    return value.get("type", _registry(section).default) if isinstance(value, dict) else None


def load_scenario(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Load a scenario YAML file, apply ``key=value`` overrides and validate everything."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise ScenarioError(f"{source}: no such scenario file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{source}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: the top level must be a mapping of fields, got {type(data).__name__}")
    data.setdefault("name", path.stem)
    apply_overrides(data, overrides, source)
    try:
        scenario = _build(Scenario, data, "")
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    _validate(scenario, source)
    return scenario


#: The one flat placer section that runs stored before placer settings were typed per placer,
#: with the values that meant "not set" (dropped when the stored type has no such field).
_LEGACY_PLACER_UNSET = {"checkpoint": None, "euler_steps": 1, "repair_m": 0.0}


def _migrate_sections(data: dict) -> dict:
    """A stored scenario's stage sections with the fields its type never had dropped.

    Runs stored before the settings were typed per type kept one flat section per stage: the
    navigator's ``clip_weights`` for every backend, the follower's tolerances for ``teleport``.
    The type ignored those, so they are dropped; a placer's flat fields only where unset. A
    navigator stored before ``memory_antialias`` existed toured multisampled, and still does (one
    stored before ``oblique_weight`` scores every front view alike, one stored before
    ``side_rule`` keeps the ``rank`` rule, a learned one stored before ``front_weight`` scores
    by the cosine alone); a
    policy stored before ``language`` existed acts under the raw instruction.
    """
    out = dict(data)
    for section in STAGE_SECTIONS:
        value = out.get(section)
        kind = _section_type(out, section)
        cls = _registry(section).get(kind) if isinstance(kind, str) else None
        if cls is None:
            continue
        names = {f.name for f in fields(cls)}
        if section == "placer":
            kept = {k: v for k, v in value.items()
                    if k in names or k not in _LEGACY_PLACER_UNSET or v != _LEGACY_PLACER_UNSET[k]}
        else:
            kept = {k: v for k, v in value.items() if k in names}
        if section == "navigator" and "memory_antialias" in names:
            # Tours were multisampled before the setting existed: a stored run keeps its memories.
            kept.setdefault("memory_antialias", True)
        if section == "navigator" and "oblique_weight" in names:
            kept.setdefault("oblique_weight", 0.0)  # every front view alike, as before the setting
        if section == "navigator" and "side_rule" in names:
            kept.setdefault("side_rule", "rank")  # the rule before the setting
        if section == "navigator" and "front_weight" in names:
            kept.setdefault("front_weight", 0.0)  # the learned cosine alone, as before the setting
        if section == "policy" and "language" in names:
            kept.setdefault("language", "raw")  # the instruction as given, as before grounding
        out[section] = kept
    return out


def scenario_from_dict(data: dict, source: str = "<dict>") -> Scenario:
    """Rebuild a scenario from :meth:`Scenario.to_dict` output (e.g. a run's scenario.json).

    A run stored before stage settings were typed per type is read with the fields its types
    never had dropped (:func:`_migrate_sections`).
    """
    try:
        scenario = _build(Scenario, _migrate_sections(dict(data)), "")
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    _validate(scenario, source)
    return scenario
