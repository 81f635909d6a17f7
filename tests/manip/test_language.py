"""Instruction grounding: the policy acts under the nearest training phrasing."""

import re

import numpy as np
import pytest

from manip.bc.language import InstructionGrounding, training_phrasings
from ovmm.world.tasks import TASKS


def test_training_phrasings_fill_every_slot_and_leave_out_the_heldout_pool():
    phrasings = training_phrasings()
    assert len(phrasings) == len(set(phrasings))
    assert not any("{" in p for p in phrasings)
    assert "light the front left burner" in phrasings and "close the drawer in the middle" in phrasings
    for cls in TASKS.values():
        for template in cls.heldout_instructions:
            pattern = re.sub(r"\\\{\w+\\\}", ".+", re.escape(template))
            assert not any(re.fullmatch(pattern, p) for p in phrasings), template


@pytest.fixture(scope="module")
def grounding():
    return InstructionGrounding()


def test_a_training_phrasing_grounds_to_itself(grounding):
    for phrase in ("shut the drawer", "turn the back right burner on", "close the left drawer"):
        assert grounding.ground(phrase) == (phrase, 1.0)


@pytest.mark.parametrize("instruction, expected", [
    ("ignite the front left burner", "light the front left burner"),
    ("get the left drawer closed", "push the left drawer closed"),
    ("run the faucet", "turn on the faucet"),
])
def test_a_paraphrase_grounds_to_its_task_with_its_slots(grounding, instruction, expected):
    phrase, similarity = grounding.ground(instruction)
    assert phrase == expected and 0.5 < similarity < 1.0


def test_the_policy_acts_under_the_grounded_phrasing(grounding):
    from manip.policies import make_policy
    from manip.settings import SHIPPED_POLICY
    from ovmm.text import shared_encoder
    from ovmm.world.kitchen import build_kitchen
    from ovmm.world.tasks import get_task

    task = get_task("turn_on_stove", build_kitchen(0, 0))
    inst = task.sample(np.random.default_rng(0), "heldout")
    grounded = make_policy("bc_transformer", checkpoint=str(SHIPPED_POLICY))
    raw = make_policy("bc_transformer", checkpoint=str(SHIPPED_POLICY), language="raw")
    grounded.reset(None, task, inst)
    raw.reset(None, task, inst)
    assert grounded.grounded_instruction == grounding.ground(inst.instruction)[0] != inst.instruction
    assert raw.grounded_instruction == inst.instruction and raw.grounding_similarity is None
    expected = shared_encoder().encode([grounded.grounded_instruction])
    assert np.array_equal(grounded._lang.numpy(), expected)
    # The grounding table leaves the shared cache alone: nothing else sees batch-encoded vectors.
    assert "turn on the back left burner" not in shared_encoder()._cache
    with pytest.raises(ValueError, match=r"valid: \['nearest_training', 'raw'\]"):
        make_policy("bc_transformer", checkpoint=str(SHIPPED_POLICY), language="exact")
