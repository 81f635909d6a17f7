"""The manipulation policies an episode can hand off to, by registry name.

A policy has ``reset(env, task, instance)``, ``act(env) -> action (10,)`` and a ``done`` flag; the
episode loop steps it until the task's predicate holds, the task's horizon runs out or ``done``
(:func:`manip.loop.roll_out`). Its class builds it from a scenario's ``policy`` section
(``from_scenario``), so a new policy is one class and its registration.

* ``scripted_expert``: the task family's scripted expert (:mod:`manip.experts`). It reads privileged
  simulator state (fixture sites and joints): an upper reference, not a learned policy.
* ``bc_transformer``: the fixed multi-task bc-transformer, loaded from a checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from manip.settings import (
    POLICY_SETTINGS,
    SHIPPED_POLICY,
    BCTransformerSettings,
    PolicySettings,
    ScriptedExpertSettings,
)

__all__ = ["POLICIES", "SHIPPED_POLICY", "make_policy", "policy_class", "register_policy"]

POLICIES: dict[str, type] = {}


def register_policy(name: str, settings: type[PolicySettings] | None = None) -> Callable[[type], type]:
    """Class decorator adding a policy to :data:`POLICIES` under ``name``.

    ``settings`` (a :class:`~manip.settings.PolicySettings` subclass) is what a scenario's
    ``policy: {type: name, ...}`` loads; without one the policy has nothing to set.
    """

    def wrap(cls: type) -> type:
        if name in POLICIES:
            raise ValueError(f"policy {name!r} registered twice")
        POLICY_SETTINGS.register_component(name, cls, settings)
        cls.name = name
        POLICIES[name] = cls
        return cls

    return wrap




def policy_class(name: str) -> type:
    """A registered policy class; an unknown name lists the valid ones."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; valid policies: {sorted(POLICIES)}")
    return POLICIES[name]


def make_policy(name: str, **cfg):
    """Build a registered policy; an unknown name lists the valid ones."""
    return policy_class(name)(**cfg)


@register_policy("scripted_expert", settings=ScriptedExpertSettings)
class ScriptedExpertPolicy:
    """The scripted expert of the episode's task, as a policy (privileged state; see module doc)."""

    def __init__(self):
        self._expert = None

    @classmethod
    def from_scenario(cls, policy) -> ScriptedExpertPolicy:
        """Build it from a scenario's ``policy`` section (nothing to read)."""
        return cls()

    def reset(self, env, task, instance) -> None:
        """Start the task's expert on this instance."""
        from manip.experts import make_expert

        self._expert = make_expert(task.name)
        self._expert.reset(env, task, instance)

    @property
    def done(self) -> bool:
        """Whether the expert has finished its last phase."""
        return self._expert is not None and self._expert.done

    def act(self, env) -> np.ndarray:
        """The expert's next action."""
        return self._expert.act(env)


@register_policy("bc_transformer", settings=BCTransformerSettings)
class BCTransformerPolicy:
    """The multi-task bc-transformer (:mod:`manip.bc`), acting under the instance's instruction.

    It sees the low-dimensional observations of :mod:`manip.obs` (base frame) over a rolling
    context of the last ``context_frames`` steps (padded with the episode's first frame, as in
    training) and outputs the arm+gripper action; the base part of the action is zero. ``done``
    stays False: the episode loop runs it until success or the task's horizon.

    Args:
        checkpoint: a bc-transformer checkpoint (``artifacts/policy/bc_transformer.pt`` is shipped).
        temperature: 0 takes the mean of the most likely GMM component; above 0 samples.
        config: a config (or name) the checkpoint must match; checked on load.
        seed: seed for sampling when ``temperature > 0``.
        language: ``nearest_training`` (act under the nearest training phrasing,
            :mod:`manip.bc.language`) or ``raw``; after :meth:`reset`, ``grounded_instruction``
            and ``grounding_similarity`` say what the policy acted under.
    """

    done = False

    @classmethod
    def from_scenario(cls, policy: BCTransformerSettings) -> BCTransformerPolicy:
        """``policy.checkpoint`` (unset: :data:`SHIPPED_POLICY`)."""
        return cls(checkpoint=policy.resolved_checkpoint(), language=policy.language)

    def __init__(self, checkpoint=None, temperature: float = 0.0, config=None, seed: int = 0,
                 language: str = "nearest_training"):
        if checkpoint is None:
            raise ValueError("the bc_transformer policy needs a checkpoint: pass checkpoint=<path> (the "
                             "shipped one is artifacts/policy/bc_transformer.pt; train one with "
                             "manip.bc.train_policy)")
        import torch

        from manip.bc.checkpoint import load_checkpoint
        from manip.settings import LANGUAGE_MODES

        if language not in LANGUAGE_MODES:
            raise ValueError(f"unknown language mode {language!r}; valid: {list(LANGUAGE_MODES)}")
        self.language = language
        self._grounding = None
        self.grounded_instruction: str | None = None
        self.grounding_similarity: float | None = None

        self._torch = torch
        self.model, self.normaliser, _ = load_checkpoint(checkpoint, config)
        self.cfg = self.model.cfg
        self.temperature = temperature
        self._generator = torch.Generator().manual_seed(seed)
        self._frames: list[np.ndarray] = []
        self._lang = None
        self._task = self._instance = None

    def reset(self, env, task, instance) -> None:
        """Embed the instance's instruction (grounded as ``language`` says) and start an empty context."""
        from ovmm.text import shared_encoder

        self._task, self._instance = task, instance
        text, similarity = instance.instruction, None
        if self.language == "nearest_training":
            if self._grounding is None:
                from manip.bc.language import InstructionGrounding

                self._grounding = InstructionGrounding()
            text, similarity = self._grounding.ground(instance.instruction)
        self.grounded_instruction, self.grounding_similarity = text, similarity
        # Encoded alone, as in raw mode: a training phrasing gives the same bits either way.
        self._lang = self._torch.from_numpy(shared_encoder().encode([text]))
        self._frames = []

    def act(self, env) -> np.ndarray:
        """The next action (10,): the model's arm+gripper action and a zero base velocity."""
        from manip.bc.data import obs_frame
        from manip.obs import low_dim_obs
        from ovmm.world.env import ACTION_DIM

        obs = low_dim_obs(env, self._task, self._instance, self.cfg.obs_keys)
        self._frames.append(self.normaliser.obs(obs_frame(obs, self.cfg)))
        T = self.cfg.context_frames
        self._frames = self._frames[-T:]
        context = [self._frames[0]] * (T - len(self._frames)) + self._frames
        x = self._torch.from_numpy(np.stack(context))[None]
        a = self.model.act(x, self._lang, self.temperature, self._generator)[0].numpy()
        action = np.zeros(ACTION_DIM)
        action[: len(a)] = np.clip(self.normaliser.unaction(a), -1.0, 1.0)
        return action
