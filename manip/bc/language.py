"""What the policy is told: an instruction grounded in the phrasings it was trained on.

The bc-transformer is conditioned on the MiniLM embedding of the instruction, and it was trained
on the training pools' phrasings only (:func:`manip.bc.data.training_paraphrases`). An embedding
it never saw (a held-out paraphrase, a user's own words) lands somewhere between those it learnt,
and the policy's behaviour there is undefined: "ignite the front left burner" succeeded 10 % of
the time from the oracle pose where "light the front left burner" succeeded 60 %.

``nearest_training`` grounds an instruction in the training phrasing whose embedding is nearest
(cosine), over every task's training templates with their slots (burner, side) filled in, and
the policy acts under that phrasing's embedding. A training phrasing grounds to itself, so
training-pool episodes are the same bits as with ``raw`` (the instruction as given). The
instruction's target still comes from the task instance (the observation holds the named knob
or drawer), so grounding only has to find the task and its slots.
"""

from __future__ import annotations

import functools
import re

import numpy as np


@functools.cache
def training_phrasings() -> tuple[str, ...]:
    """Every task's training templates with every value of their slots filled in (deduplicated)."""
    from ovmm.world.kitchen import BURNERS
    from ovmm.world.tasks import TASKS

    out: dict[str, None] = {}
    for name in sorted(TASKS):
        cls = TASKS[name]
        sides = getattr(cls, "side_phrases", {})
        for template in cls.train_instructions:
            slots = set(re.findall(r"\{(\w+)\}", template))
            if slots <= {"burner"}:
                values = [{"burner": b.replace("_", " ")} for b in BURNERS] if slots else [{}]
            elif slots <= {"side", "side_phrase"}:
                values = [{"side": side, "side_phrase": phrase} for side, phrase in sides.items()]
            else:
                raise ValueError(f"task {name}: training template {template!r} has slots {sorted(slots)} "
                                 "that language grounding cannot fill (known: burner, side, side_phrase)")
            out.update((template.format(**v), None) for v in values)
    return tuple(out)


class InstructionGrounding:
    """Nearest training phrasing of an instruction, by cosine similarity of MiniLM embeddings."""

    def __init__(self, encode=None, phrasings: tuple[str, ...] | None = None):
        if encode is None:  # the shared MiniLM, leaving its cache as it was (TextEncoder.encode_uncached)
            from ovmm.text import shared_encoder

            encode = shared_encoder().encode_uncached
        self.phrasings = phrasings or training_phrasings()
        table = np.asarray(encode(list(self.phrasings)), dtype=np.float64)
        self._table = table / np.linalg.norm(table, axis=1, keepdims=True)
        self._encode = encode

    def ground(self, instruction: str) -> tuple[str, float]:
        """(the nearest training phrasing, its cosine similarity to the instruction)."""
        if instruction in self.phrasings:
            return instruction, 1.0
        e = np.asarray(self._encode([instruction]), dtype=np.float64)[0]
        sims = self._table @ (e / np.linalg.norm(e))
        j = int(np.argmax(sims))
        return self.phrasings[j], float(sims[j])
