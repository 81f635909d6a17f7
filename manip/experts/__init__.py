"""Scripted experts for the seven kitchen tasks, and the episode runner demo generation uses.

One expert per task family (:mod:`manip.experts.scripted`); the drawer expert serves the plain and
both disambiguation drawer tasks (it acts on the instance's named drawer). Experts read privileged
simulator state (fixture sites and joints), see :mod:`manip.experts.base`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from manip.experts.base import Expert
from manip.experts.scripted import DoorExpert, DrawerExpert, FaucetExpert, KnobExpert, MicrowaveExpert
from manip.loop import roll_out
from ovmm.world.geometry import BasePose

#: Task name -> expert class.
EXPERTS: dict[str, type[Expert]] = {
    "close_drawer": DrawerExpert,
    "close_drawer_disambig": DrawerExpert,
    "close_drawer_disambig_three": DrawerExpert,
    "close_single_door": DoorExpert,
    "turn_on_microwave": MicrowaveExpert,
    "turn_on_sink_faucet": FaucetExpert,
    "turn_on_stove": KnobExpert,
}


def make_expert(task_name: str) -> Expert:
    """A fresh expert for a task; an unknown name gets the list of valid ones."""
    if task_name not in EXPERTS:
        raise ValueError(f"no expert for task {task_name!r}; valid tasks: {sorted(EXPERTS)}")
    return EXPERTS[task_name]()


def expert_start_pose(task, fixture, role: str = "") -> BasePose:
    """Base pose the experts are scored from: the task's oracle pose."""
    return task.oracle_pose(fixture, role)


@dataclass(frozen=True)
class ActionNoise:
    """DART-style perturbation of executed expert actions (std in OSC input units, 1 = 0.05 m / 0.5 rad).

    Attributes:
        pos_std: std of the noise on the three position inputs.
        rot_std: std of the noise on the three axis-angle inputs.
    """

    pos_std: float = 0.0
    rot_std: float = 0.0


@dataclass
class EpisodeResult:
    """Outcome of one expert episode.

    With ``record``, ``obs[key]`` is (T, ...) observed before each action, ``actions`` (T, 10),
    ``states`` (T, state_dim) the simulator state each action was taken from, ``rewards`` (T,) 1
    where the task predicate holds after the step, ``dones`` (T,) 1 on the last step.
    """

    success: bool
    steps: int
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    actions: np.ndarray | None = None
    states: np.ndarray | None = None
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None


def noisy_action(action: np.ndarray, noise: ActionNoise | None,
                 rng: np.random.Generator | None) -> np.ndarray:
    """The action the env executes: ``action`` plus Gaussian noise on the arm dims, clipped to [-1, 1]."""
    if noise is None or (noise.pos_std <= 0 and noise.rot_std <= 0):
        return action
    out = np.array(action, dtype=float)
    out[:3] += rng.normal(0.0, noise.pos_std, 3)
    out[3:6] += rng.normal(0.0, noise.rot_std, 3)
    out[:6] = np.clip(out[:6], -1.0, 1.0)
    return out


def run_expert_episode(env, task, instance, expert: Expert, base_pose: BasePose, max_steps: int,
                       record: bool = False, noise: ActionNoise | None = None,
                       rng: np.random.Generator | None = None) -> EpisodeResult:
    """Reset the env to the instance at ``base_pose`` and run the expert until it is done.

    The episode ends when the expert has finished its last phase (its retreat included) or after
    ``max_steps``; success is the task predicate at the end. With ``noise`` (DART-style), the env
    executes a perturbed action (:func:`noisy_action`, drawn from ``rng``) while the recorded
    action stays the expert's clean one, so the demos show the expert recovering from the states
    the perturbations lead to.
    """
    if noise is not None and rng is None:
        raise ValueError("action noise needs an rng")
    from manip.obs import low_dim_obs  # manip.obs imports manip.experts.base

    env.reset()
    task.apply(env, instance)
    env.set_base_pose(base_pose)
    expert.reset(env, task, instance)
    obs: dict[str, list] = {}
    actions, states, rewards = [], [], []

    def observe():
        for k, v in low_dim_obs(env, task, instance).items():
            obs.setdefault(k, []).append(v)
        states.append(env.get_state())

    def keep(action, outcome):
        actions.append(action)
        rewards.append(float(outcome.success))

    result = roll_out(env, task, instance, expert, max_steps, stop_on_success=False,
                      before_act=observe if record else None,
                      perturb=None if noise is None else (lambda a: noisy_action(a, noise, rng)),
                      after_step=keep if record else None)
    success, steps = result.success, result.steps
    if not record:
        return EpisodeResult(success, steps)
    if len(states) > steps:  # the observation taken before the loop ended had no action
        states.pop()
        for v in obs.values():
            v.pop()
    dones = np.zeros(steps)
    if steps:
        dones[-1] = 1.0
    return EpisodeResult(success, steps, {k: np.asarray(v) for k, v in obs.items()},
                         np.asarray(actions).reshape(steps, -1), np.asarray(states),
                         np.asarray(rewards), dones)
