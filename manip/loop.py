"""The one closed-loop rollout of a manipulation policy or expert, used by every caller.

The harness's manipulation stage (:meth:`ovmm.stages.Stages.manipulate`), ``ovmm eval policy``
and ``ovmm basin`` (:func:`manip.bc.evaluate.run_policy_episode`), ``ovmm data rollouts`` and the
demonstrations (:func:`manip.experts.run_expert_episode`) all step through :func:`roll_out`, so
a policy judged from the oracle pose and the same policy inside an episode stop by the same rule.

Stop rule, checked before every step:

- ``success``: the task's predicate holds (only with ``stop_on_success``; the experts run their
  last phase, the retreat, to the end and are judged there);
- ``done``: the policy or expert says it has nothing left to do (a scripted policy past its last
  phase; the learned policy never is);
- ``horizon``: ``max_steps`` steps were taken.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ovmm.world.tasks import Task, TaskInstance, TaskOutcome

#: Why a rollout ended.
STOP_REASONS = ("success", "done", "horizon")


@dataclass(frozen=True)
class Rollout:
    """A rollout's end: the task's outcome on the final state, the steps taken and why it stopped."""

    outcome: TaskOutcome
    steps: int
    stopped: str

    @property
    def success(self) -> bool:
        """The task's predicate on the final state."""
        return self.outcome.success


def roll_out(env, task: Task, instance: TaskInstance, actor, max_steps: int, stop_on_success: bool = True,
             before_act: Callable[[], None] | None = None,
             perturb: Callable[[np.ndarray], np.ndarray] | None = None,
             after_step: Callable[[np.ndarray, TaskOutcome], None] | None = None) -> Rollout:
    """Step ``actor`` (``act(env) -> action`` and a ``done`` flag, already reset) from the current state.

    Args:
        env: The kitchen environment, in the episode's start state.
        task: The task whose predicate judges the state.
        instance: The task instance.
        actor: A policy (:mod:`manip.policies`) or an expert (:mod:`manip.experts`).
        max_steps: Step budget (the task's horizon for a policy).
        stop_on_success: End as soon as the predicate holds (policies); False runs an expert until
            it is done or out of steps.
        before_act: Called before each ``act`` (a demonstration records its observation there).
        perturb: Maps the action to the one executed (DART-style action noise); the action the
            actor chose is what ``after_step`` sees.
        after_step: Called after each step with the chosen action and the new outcome.

    Returns:
        The :class:`Rollout`; ``stopped`` is one of :data:`STOP_REASONS`.
    """
    outcome = task.evaluate(env, instance)
    steps = 0
    while True:
        if stop_on_success and outcome.success:
            stopped = "success"
            break
        if steps >= max_steps:
            stopped = "horizon"
            break
        if actor.done:
            stopped = "done"
            break
        if before_act is not None:
            before_act()
        action = actor.act(env)
        if actor.done:  # its last phase ended before this step: nothing left to do
            stopped = "done"
            break
        env.step(action if perturb is None else perturb(action))
        steps += 1
        outcome = task.evaluate(env, instance)
        if after_step is not None:
            after_step(action, outcome)
    return Rollout(outcome, steps, stopped)
