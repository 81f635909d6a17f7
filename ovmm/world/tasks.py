"""The seven kitchen tasks: instructions, randomisation, success predicates and oracle base poses.

Each task is a registered class whose docstring states what it is, following RoboCasa's
definitions. A task instance is drawn from a seeded ``numpy.random.Generator``; it names the
target fixture, the manipulation instruction handed to the policy (``instruction``) and the full
instruction a user would give (``full_instruction``, with the grounding phrase the navigator uses).

Instruction pools: ``train`` paraphrases may be used for training; ``heldout`` paraphrases never
are.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ovmm.world.camera import EGO_FOVY_DEG
from ovmm.world.geometry import BasePose
from ovmm.world.kitchen import BURNERS, FixtureSpec, Kitchen, facing_pose

POOLS = ("train", "heldout")
CLOSED_SHARE = 0.05  # a drawer or door counts as closed at or below 5 % of its range
#: Stand-off of the start view (:meth:`Task.start_view_pose`) in front of the target's counter.
START_VIEW_STANDOFF_M = 1.5

TASKS: dict[str, type[Task]] = {}


def register_task(name: str):
    """Class decorator adding a task to :data:`TASKS` under ``name``."""

    def wrap(cls):
        if name in TASKS:
            raise ValueError(f"task {name!r} registered twice")
        cls.name = name
        TASKS[name] = cls
        return cls

    return wrap


def get_task(name: str, kitchen: Kitchen) -> Task:
    """Instantiate a task for a kitchen; an unknown name gets the list of valid ones."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {sorted(TASKS)}")
    return TASKS[name](kitchen)


def resolve_target(task: Task, target: str | None) -> str | None:
    """The fixture name ``target`` means for ``task``: a candidate's name, or a word of :meth:`Task.named`.

    None stays None (the episode draws its target). Anything else is an error listing the valid
    targets of the task in this layout.
    """
    if target is None:
        return None
    names = [f.name for f in task.candidates()]
    if target in names:
        return target
    named = task.named()
    if target in named:
        return named[target].name
    raise ValueError(f"task {task.name!r} in layout {task.kitchen.layout_id} has no target {target!r}; "
                     f"valid targets: {[*named, *names]}")


@dataclass(frozen=True)
class TaskInstance:
    """One randomised episode setup of a task."""

    task: str
    target: str  # fixture name
    target_role: str  # which joint or site of the fixture is acted on
    instruction: str  # the manipulation instruction (what the placer and the policy get)
    full_instruction: str  # what a user says; includes the grounding phrase for navigation
    pool: str
    paraphrase_index: int
    initial_joints: tuple[tuple[str, float], ...]  # joint name -> start value
    others: tuple[str, ...] = ()  # same-type fixtures that must not be actuated
    slots: tuple[tuple[str, str], ...] = ()  # the template slots filled in (the burner, the side)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "task": self.task, "target": self.target, "target_role": self.target_role,
            "instruction": self.instruction, "full_instruction": self.full_instruction,
            "pool": self.pool, "paraphrase_index": self.paraphrase_index,
            "initial_joints": dict(self.initial_joints), "others": list(self.others),
            "slots": dict(self.slots),
        }

    @classmethod
    def from_dict(cls, d: dict) -> TaskInstance:
        """The inverse of :meth:`to_dict`; records written before ``slots`` existed load with none."""
        return cls(task=d["task"], target=d["target"], target_role=d["target_role"],
                   instruction=d["instruction"], full_instruction=d["full_instruction"], pool=d["pool"],
                   paraphrase_index=d["paraphrase_index"], initial_joints=tuple(d["initial_joints"].items()),
                   others=tuple(d["others"]), slots=tuple(d.get("slots", {}).items()))


@dataclass(frozen=True)
class TaskOutcome:
    """A task's judgement of the simulator state: success and the sub-conditions it is made of.

    ``success`` is true exactly when every condition is (``conditions`` names them, e.g.
    ``named_closed`` and ``others_open`` for the disambiguation tasks).
    """

    success: bool
    conditions: dict[str, bool]


class Task(ABC):
    """Base class: a task in one kitchen.

    Subclasses set the instruction pools (``{slot}`` filled per instance), the fixture type, the
    policy horizon, the oracle stand-off and the role an oracle pose is computed for without an
    instance (``default_role``), and implement :meth:`_setup` and :meth:`evaluate`. The episode
    contract is the task's: where an episode starts (:meth:`start_view_pose`), what it acts on
    (the instance's ``target`` and ``target_role``), its slots, its horizon and its success with
    sub-conditions (:meth:`evaluate`).
    """

    name: ClassVar[str]
    fixture_type: ClassVar[str]
    default_role: ClassVar[str]
    train_instructions: ClassVar[tuple[str, ...]]
    heldout_instructions: ClassVar[tuple[str, ...]]
    grounding: ClassVar[str] = ""  # put before the instruction to form the full instruction
    horizon_steps: ClassVar[int] = 300
    oracle_standoff_m: ClassVar[float] = 0.7

    def __init__(self, kitchen: Kitchen):
        self.kitchen = kitchen
        if not self.candidates():
            raise ValueError(f"layout {kitchen.layout_id} has no {self.fixture_type} for task "
                             f"{self.name!r}")

    # -- targets and instructions -----------------------------------------------------------
    def candidates(self) -> list[FixtureSpec]:
        """Fixtures this task may target in this kitchen."""
        return self.kitchen.fixtures_of(self.fixture_type)

    def named(self) -> dict[str, FixtureSpec]:
        """Words that name a candidate (the disambiguation tasks' sides) -> that fixture; none here."""
        return {}

    def instructions(self, pool: str) -> tuple[str, ...]:
        """The paraphrase templates of a pool."""
        if pool not in POOLS:
            raise ValueError(f"unknown instruction pool {pool!r}; valid: {list(POOLS)}")
        return self.train_instructions if pool == "train" else self.heldout_instructions

    def paraphrases(self, instance: TaskInstance, pool: str = "train") -> list[str]:
        """Every template of ``pool`` filled with the instance's slots (its burner, its side)."""
        slots = dict(instance.slots)
        return [t.format(**slots) for t in self.instructions(pool)]

    def example_instruction(self) -> str:
        """A representative full instruction (first training paraphrase)."""
        inst = self.sample(np.random.default_rng(0), "train")
        return inst.full_instruction

    def sample(self, rng: np.random.Generator, pool: str = "train",
               target: str | None = None) -> TaskInstance:
        """Draw a target (or use the named one), a paraphrase and the fixtures' start states."""
        templates = self.instructions(pool)
        names = [f.name for f in self.candidates()]
        if target is not None and target not in names:
            raise ValueError(f"task {self.name!r} cannot target {target!r} in layout "
                             f"{self.kitchen.layout_id}; valid targets: {names}")
        choice = names.index(target) if target is not None else int(rng.integers(len(names)))
        target, role, slots, joints, others = self._setup(rng, choice)
        k = int(rng.integers(len(templates)))
        instruction = templates[k].format(**slots)
        grounding = self.grounding.format(**slots)
        full = f"{grounding} {instruction}".strip()
        return TaskInstance(task=self.name, target=target.name, target_role=role,
                            instruction=instruction, full_instruction=full, pool=pool,
                            paraphrase_index=k, initial_joints=tuple(joints),
                            others=tuple(others), slots=tuple(sorted(slots.items())))

    @abstractmethod
    def _setup(self, rng: np.random.Generator, choice: int):
        """For candidate ``choice``: (target, role, template slots, [(joint, start)], others)."""

    # -- episode ----------------------------------------------------------------------------
    def apply(self, env, instance: TaskInstance) -> None:
        """Put the fixtures into the instance's start state (after ``env.reset()``)."""
        for joint, value in instance.initial_joints:
            env.set_joint_qpos(joint, value)

    @abstractmethod
    def evaluate(self, env, instance: TaskInstance) -> TaskOutcome:
        """The task's exact success predicate on the current simulator state, with its sub-conditions."""

    def success(self, env, instance: TaskInstance) -> bool:
        """``evaluate(env, instance).success``."""
        return self.evaluate(env, instance).success

    def target_fixture(self, instance: TaskInstance) -> FixtureSpec:
        """The instance's target fixture."""
        return self.kitchen.fixture(instance.target)

    def start_view_pose(self, instance: TaskInstance) -> BasePose:
        """The centre of an episode's ``view_pose`` start distribution.

        Facing the target's module from :data:`START_VIEW_STANDOFF_M`; the disambiguation tasks
        start where every candidate is in view.
        """
        return facing_pose(self.target_fixture(instance), self.kitchen, START_VIEW_STANDOFF_M)

    def oracle_pose(self, fixture: FixtureSpec, role: str = "") -> BasePose:
        """Base pose from which the scripted expert is meant to succeed on ``fixture``."""
        return facing_pose(fixture, self.kitchen, self.oracle_standoff_m,
                           self._oracle_lateral_m(fixture, role))

    def _oracle_lateral_m(self, fixture: FixtureSpec, role: str) -> float:
        return 0.0


def _outcome(**conditions: bool) -> TaskOutcome:
    conditions = {k: bool(v) for k, v in conditions.items()}
    return TaskOutcome(all(conditions.values()), conditions)


def _open_share(env, fixture: FixtureSpec, role: str) -> float:
    j = fixture.joint(role)
    lo, hi = j.range
    return (env.joint_qpos(j.name) - lo) / (hi - lo)


def _open_start(fixture: FixtureSpec, role: str, rng: np.random.Generator) -> tuple[str, float]:
    j = fixture.joint(role)
    lo, hi = j.range
    return j.name, float(lo + rng.uniform(0.90, 1.00) * (hi - lo))


@register_task("close_drawer")
class CloseDrawer(Task):
    """Close the one open drawer.

    Instructions: "close the drawer" and paraphrases (5 train, 5 held out).
    Randomised: which top drawer of the kitchen is the target; it starts 90-100 % open, every
    other drawer closed.
    Success: the target drawer's slide is at or below 5 % of its travel.
    """

    fixture_type = "drawer"
    default_role = "slide"
    train_instructions = ("close the drawer", "push the drawer closed", "shut the drawer",
                          "close the open drawer", "push the open drawer shut")
    heldout_instructions = ("slide the drawer in", "push that drawer back in",
                            "get the drawer closed", "make the drawer shut",
                            "close up the drawer")
    # The open drawer (up to 0.46 m with its handle) must clear the base with the planner's margin.
    oracle_standoff_m = 0.95

    def candidates(self):
        """Top drawers only: lower ones are below the policy's workspace."""
        return [f for f in self.kitchen.fixtures_of("drawer") if f.level == "top"]

    def _setup(self, rng, choice):
        target = self.candidates()[choice]
        return target, "slide", {}, [_open_start(target, "slide", rng)], []

    def evaluate(self, env, instance):
        """``target_closed``: the drawer at or below 5 % of its travel."""
        share = _open_share(env, self.target_fixture(instance), "slide")
        return _outcome(target_closed=share <= CLOSED_SHARE)


@register_task("close_single_door")
class CloseSingleDoor(Task):
    """Close the open single-door cabinet.

    Instructions: "close the cabinet door" and paraphrases (5 train, 5 held out).
    Randomised: which single-door cabinet is the target; its door starts 90-100 % open.
    Success: the door's hinge is at or below 5 % of its range.
    """

    fixture_type = "door"
    default_role = "hinge"
    train_instructions = ("close the cabinet door", "shut the cabinet door",
                          "close the door of the cabinet", "push the cabinet door closed",
                          "close the open cabinet")
    heldout_instructions = ("swing the cabinet door shut", "get the cupboard door closed",
                            "push the cupboard shut", "close the cupboard",
                            "make the cabinet door close")
    # The door's free edge sweeps a 0.6 m circle round the hinge; from here the base clears it.
    oracle_standoff_m = 0.95

    def _setup(self, rng, choice):
        target = self.candidates()[choice]
        return target, "hinge", {}, [_open_start(target, "hinge", rng)], []

    def evaluate(self, env, instance):
        """``door_closed``: the hinge at or below 5 % of its range."""
        share = _open_share(env, self.target_fixture(instance), "hinge")
        return _outcome(door_closed=share <= CLOSED_SHARE)

    def _oracle_lateral_m(self, fixture, role):
        # Stand off the hinge side so the swinging door clears the base.
        return 0.22 if fixture.level == "left_hinge" else -0.22


@register_task("turn_on_microwave")
class TurnOnMicrowave(Task):
    """Press the microwave's start button with its door closed.

    Instructions: "turn on the microwave" and paraphrases (5 train, 5 held out).
    Randomised: nothing but the paraphrase (one microwave per kitchen); the door starts closed.
    Success: the start button latched on (gripper contact with the button while the door is at
    most 0.05 rad open) and the gripper is at least 0.15 m from the button.
    """

    fixture_type = "microwave"
    default_role = "button"
    train_instructions = ("turn on the microwave", "press the start button on the microwave",
                          "start the microwave", "switch the microwave on",
                          "push the microwave's start button")
    heldout_instructions = ("get the microwave running", "power up the microwave",
                            "hit start on the microwave", "set the microwave going",
                            "activate the microwave")
    oracle_standoff_m = 0.65
    min_gripper_distance_m: ClassVar[float] = 0.15

    def _setup(self, rng, choice):
        target = self.candidates()[choice]
        return target, "button", {}, [(target.joint("door").name, 0.0)], []

    def evaluate(self, env, instance):
        """``latched_on`` and ``gripper_clear`` (backed off at least 0.15 m from the button)."""
        button = env.site_xpos(self.target_fixture(instance).site("button"))
        clear = float(np.linalg.norm(env.eef_pos() - button)) >= self.min_gripper_distance_m
        return _outcome(latched_on=bool(env.microwave_on), gripper_clear=clear)

    def _oracle_lateral_m(self, fixture, role):
        return 0.10  # the button panel is on the microwave's right


@register_task("turn_on_sink_faucet")
class TurnOnSinkFaucet(Task):
    """Turn the sink's lever faucet on.

    Instructions: "turn on the faucet" and paraphrases (5 train, 5 held out).
    Randomised: the lever's start angle within the off band (|angle| <= 0.05 rad).
    Success: the lever angle is in the "on" band, 0.40 rad <= |angle| <= its limit.
    """

    fixture_type = "sink"
    default_role = "lever"
    train_instructions = ("turn on the faucet", "turn on the sink", "turn the faucet on",
                          "open the tap", "start the water at the sink")
    heldout_instructions = ("get the water running", "switch the tap on",
                            "let the water run in the sink", "turn the tap on",
                            "run the faucet")
    oracle_standoff_m = 0.50
    on_band_rad: ClassVar[float] = 0.40

    def _setup(self, rng, choice):
        target = self.candidates()[choice]
        return target, "lever", {}, [(target.joint("lever").name,
                                      float(rng.uniform(-0.05, 0.05)))], []

    def evaluate(self, env, instance):
        """``lever_on``: the lever angle's magnitude at least 0.40 rad."""
        j = self.target_fixture(instance).joint("lever")
        return _outcome(lever_on=abs(env.joint_qpos(j.name)) >= self.on_band_rad)


@register_task("turn_on_stove")
class TurnOnStove(Task):
    """Turn on the named burner of the stove next to the pot.

    Instructions: "turn on the {burner} burner" and paraphrases (5 train, 5 held out); the full
    instruction starts "at the stove next to the pot,".
    Randomised: which of the four burners is named; every knob starts off (0 rad).
    Success: the named burner's knob is turned at least 0.35 rad.
    """

    fixture_type = "stove"
    default_role = "knob_front_left"  # no oracle pose depends on the burner
    train_instructions = ("turn on the {burner} burner", "switch on the {burner} burner",
                          "light the {burner} burner", "turn the {burner} burner on",
                          "turn on the stove's {burner} burner")
    heldout_instructions = ("fire up the {burner} burner", "get the {burner} burner going",
                            "ignite the {burner} burner", "start the {burner} burner",
                            "put the {burner} burner on")
    grounding = "at the stove next to the pot,"
    oracle_standoff_m = 0.65
    on_angle_rad: ClassVar[float] = 0.35

    def _setup(self, rng, choice):
        target = self.candidates()[choice]
        burner = BURNERS[int(rng.integers(len(BURNERS)))]
        joints = [(target.joint(f"knob_{b}").name, 0.0) for b in BURNERS]
        return target, f"knob_{burner}", {"burner": burner.replace("_", " ")}, joints, []

    def evaluate(self, env, instance):
        """``named_knob_on``: the named knob at or beyond 0.35 rad."""
        j = self.target_fixture(instance).joint(instance.target_role)
        return _outcome(named_knob_on=env.joint_qpos(j.name) >= self.on_angle_rad)


class _DisambigBase(Task):
    """Shared logic of the drawer disambiguation tasks."""

    fixture_type = "drawer"
    default_role = "slide"
    sides: ClassVar[tuple[str, ...]]
    side_phrases: ClassVar[dict[str, str]] = {"left": "on the left", "middle": "in the middle",
                                              "right": "on the right"}
    train_instructions = ("close the {side} drawer", "push the {side} drawer closed",
                          "shut the {side} drawer", "close the drawer {side_phrase}",
                          "push the drawer {side_phrase} shut")
    heldout_instructions = ("slide the {side} drawer in", "push the {side} drawer back in",
                            "get the {side} drawer closed", "shut the drawer that is {side_phrase}",
                            "the {side} drawer needs closing")
    oracle_standoff_m = CloseDrawer.oracle_standoff_m

    def candidates(self):
        """The disambiguation run's drawers, named left to right.

        Raises:
            ValueError: The layout has no run of three drawers (the task cannot be posed there).
        """
        names = self.kitchen.disambig_drawers
        if len(names) != 3:
            raise ValueError(f"layout {self.kitchen.layout_id} has no run of three top drawers: "
                             f"{self.name} cannot be posed there")
        chosen = (names[0], names[2]) if len(self.sides) == 2 else names
        return [self.kitchen.fixture(n) for n in chosen]

    def named(self) -> dict[str, FixtureSpec]:
        """Side word -> drawer."""
        return dict(zip(self.sides, self.candidates(), strict=True))

    def _setup(self, rng, choice):
        named = self.named()
        side = self.sides[choice]
        target = named[side]
        joints = [_open_start(f, "slide", rng) for f in named.values()]
        others = [f.name for s, f in named.items() if s != side]
        return target, "slide", {"side": side, "side_phrase": self.side_phrases[side]}, \
            joints, others

    def evaluate(self, env, instance):
        """``named_closed`` (<= 5 %) and ``others_open`` (every other drawer still above 5 %)."""
        return _outcome(
            named_closed=_open_share(env, self.target_fixture(instance), "slide") <= CLOSED_SHARE,
            others_open=all(_open_share(env, self.kitchen.fixture(o), "slide") > CLOSED_SHARE
                            for o in instance.others))

    def start_view_pose(self, instance: TaskInstance) -> BasePose:
        """:meth:`view_pose`: every candidate drawer in view, whichever is named."""
        return self.view_pose()

    def view_pose(self) -> BasePose:
        """Start pose facing the run between the outer drawers, far enough to see them all."""
        cands = self.candidates()
        run = self.kitchen.runs[cands[0].run]
        left = run.module_centres_m[cands[0].module]
        right = run.module_centres_m[cands[-1].module]
        half_span = (right - left) / 2 + cands[0].width_m / 2
        half_fov = math.radians(EGO_FOVY_DEG) / 2
        standoff = max(1.3, 1.15 * half_span / math.tan(half_fov) + 0.2)
        x, y = run.point_world((left + right) / 2, -standoff)
        return BasePose(x, y, run.facing_heading_rad)


@register_task("close_drawer_disambig")
class CloseDrawerDisambig(_DisambigBase):
    """Close the named one of two open drawers.

    Instructions: "close the left drawer" / "close the right drawer" and paraphrases (5 train,
    5 held out per side).
    Randomised: which side is named; the leftmost and rightmost top drawers of the
    disambiguation run (more than 1 m apart) both start 90-100 % open; the robot starts where
    both are in view (:meth:`view_pose`).
    Success: the named drawer at or below 5 % of its travel while the other is still above 5 %
    (closing the other drawer is a failure).
    """

    sides = ("left", "right")


@register_task("close_drawer_disambig_three")
class CloseDrawerDisambigThree(_DisambigBase):
    """Close the named one of three open drawers (left, middle, right).

    Instructions: as :class:`CloseDrawerDisambig` with "left", "middle" or "right".
    Randomised: which drawer is named; all three top drawers of the disambiguation run start
    90-100 % open; the robot starts where all three are in view.
    Success: the named drawer at or below 5 % while both others stay above 5 %.
    """

    sides = ("left", "middle", "right")


def oracle_poses(kitchen: Kitchen) -> dict[str, dict[str, BasePose]]:
    """Every task's oracle pose for each of its target fixtures in one kitchen."""
    out: dict[str, dict[str, BasePose]] = {}
    for name in sorted(TASKS):
        task = TASKS[name](kitchen)
        out[name] = {f.name: task.oracle_pose(f) for f in task.candidates()}
    return out
