"""Typed settings of the manipulation policies, registered under their ``type``.

What a scenario's ``policy:`` section loads (:mod:`ovmm.settings`): ``policy: {type:
bc_transformer, checkpoint: my.pt}`` becomes a :class:`BCTransformerSettings`. A new policy
registers its settings class with :func:`manip.policies.register_policy` (``settings=``), or gets
one with only ``type``.

A light module (no torch, no simulator): scenario validation imports it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from ovmm.settings import Settings, SettingsRegistry

#: The shipped bc-transformer, used when a scenario names no policy checkpoint.
SHIPPED_POLICY = Path(__file__).resolve().parents[1] / "artifacts" / "policy" / "bc_transformer.pt"


#: How the bc-transformer turns an instruction into its conditioning (:mod:`manip.bc.language`).
LANGUAGE_MODES = ("nearest_training", "raw")


@dataclass(frozen=True)
class PolicySettings(Settings):
    """A manipulation policy the placer hands off to."""


@dataclass(frozen=True)
class ScriptedExpertSettings(PolicySettings):
    """``scripted_expert``: the task family's privileged expert; nothing to set."""

    type: str = "scripted_expert"


@dataclass(frozen=True)
class BCTransformerSettings(PolicySettings):
    """``bc_transformer``: ``checkpoint`` a file of ``ovmm train policy`` (unset: the shipped one).

    ``language`` is how the instruction becomes the policy's conditioning
    (:mod:`manip.bc.language`): ``nearest_training`` acts under the nearest training phrasing
    (robust to paraphrase), ``raw`` under the instruction as given.
    """

    type: str = "bc_transformer"
    checkpoint: str | None = None
    language: str = "nearest_training"
    CHOICES: ClassVar = {"language": LANGUAGE_MODES}

    def resolved_checkpoint(self) -> str:
        """The user's checkpoint, else the shipped one."""
        return self.checkpoint or str(SHIPPED_POLICY)

    def file_problems(self) -> dict[str, str]:
        """A missing file, or one that is not a bc-transformer checkpoint."""
        if self.checkpoint is None:
            return {}
        from manip.bc.checkpoint import FORMAT
        from ovmm.safe_load import checkpoint_file_problem

        _, problem = checkpoint_file_problem(self.checkpoint, FORMAT, "bc-transformer")
        return {"checkpoint": problem} if problem else {}


#: Policy settings by type.
POLICY_SETTINGS = SettingsRegistry("policy", PolicySettings, default="bc_transformer")
POLICY_SETTINGS.register("scripted_expert", ScriptedExpertSettings)
POLICY_SETTINGS.register("bc_transformer", BCTransformerSettings)
