"""The semantic navigator's rule for a sided instruction ("close the middle drawer")."""

import pytest

from nav.memory import build_memory
from nav.retrieval import SemanticRetriever
from nav.settings import SemanticNavigatorSettings
from ovmm.scenario import Scenario, ScenarioError, load_scenario, scenario_from_dict
from ovmm.world.tasks import get_task


@pytest.fixture(scope="module")
def three_drawers(env_cache):
    """Layout 0 with its three disambiguation drawers open, toured coarsely."""
    env = env_cache(0)
    memory = build_memory(0, 0, task="close_drawer_disambig_three", seed=0, spacing_m=1.0, n_headings=4,
                          progress=False, env=env)
    return memory, get_task("close_drawer_disambig_three", env.kitchen).named()


def _named_is_largest(memory, named, view: int, side: str) -> bool:
    names = list(memory.fixture_names)
    share = {s: float((memory.segmentation[view] == names.index(f.name)).mean()) for s, f in named.items()}
    return share[side] > 0 and share[side] >= max(share.values())


def test_the_view_shows_the_named_drawer_larger_than_its_rivals(three_drawers):
    memory, named = three_drawers
    retriever = SemanticRetriever()
    assert retriever.side_rule == "largest" == SemanticNavigatorSettings().side_rule
    for side in ("left", "middle", "right"):
        view = retriever.retrieve(memory, f"close the {side} drawer").view_index
        assert _named_is_largest(memory, named, view, side), side
    # The rule before: the named drawer in its place among those in view, often a small one.
    rank = SemanticRetriever.from_navigator(SemanticNavigatorSettings(side_rule="rank"))
    sides = ("left", "middle", "right")
    views = {s: rank.retrieve(memory, f"close the {s} drawer").view_index for s in sides}
    assert not all(_named_is_largest(memory, named, v, s) for s, v in views.items())


def test_a_run_stored_before_side_rule_keeps_the_rank_rule(tmp_path):
    stored = Scenario(name="old", tasks=("close_drawer",), layouts=(0,),
                      navigator=SemanticNavigatorSettings()).to_dict()
    del stored["navigator"]["side_rule"]
    assert scenario_from_dict(stored).navigator.side_rule == "rank"
    path = tmp_path / "s.yaml"
    path.write_text("name: s\ntasks: [close_drawer]\nlayouts: [0]\nnavigator: {type: semantic}\n")
    assert load_scenario(path).navigator.side_rule == "largest"
    with pytest.raises(ScenarioError, match=r"navigator.side_rule.*'biggest'.*largest.*rank"):
        load_scenario(path, ["navigator.side_rule=biggest"])
    with pytest.raises(ValueError, match="side_rule 'biggest'"):
        SemanticRetriever(side_rule="biggest")
