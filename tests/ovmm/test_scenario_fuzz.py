"""Property-based fuzzing of the scenario loader: any fields and values give a scenario or a clear
ScenarioError naming the file, never a traceback from deeper down."""

import dataclasses
import os

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moflo.settings import PLACER_SETTINGS
from ovmm.scenario import Scenario, ScenarioError, load_scenario, scenario_from_dict


def _paths(cls, prefix=""):
    out = []
    for f in dataclasses.fields(cls):
        sub = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(sub) and f.name != "placer":
            out += _paths(type(sub), f"{prefix}{f.name}.")
        else:
            out.append(f"{prefix}{f.name}")
    return out


FIELDS = sorted(set(_paths(Scenario)) | {f"placer.{f.name}" for cls in PLACER_SETTINGS.values()
                                           for f in dataclasses.fields(cls)} | {"colour", "placer.temp"})
WORDS = ["moflo", "n2m", "oracle", "semantic", "learned", "none", "teleport", "close_drawer", "train",
         "heldout", "backoff", "raw", "view_pose", "/nonexistent.pt", ""]
VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-3, 40), st.floats(allow_nan=True, allow_infinity=True),
              st.sampled_from(WORDS), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=3),
                            st.dictionaries(st.sampled_from(WORDS + ["text", "target"]), inner, max_size=2)),
    max_leaves=4)
BASE = {"name": "fuzz", "tasks": ["close_drawer"], "layouts": [0]}
# Fixed examples in CI (derandomize); FUZZ_EXAMPLES=N runs N fresh random ones per test instead.
_N = os.environ.get("FUZZ_EXAMPLES")
FUZZ = settings(max_examples=int(_N or 150), derandomize=_N is None, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(FIELDS), VALUES), max_size=4))
def test_any_overrides_give_a_scenario_or_a_clear_error(tmp_path, pairs):
    path = tmp_path / "fuzz.yaml"
    path.write_text(yaml.safe_dump(BASE))
    overrides = [f"{k}={yaml.safe_dump(v, default_flow_style=True).strip().removesuffix('...').strip()}"
                 for k, v in pairs]
    try:
        load_scenario(path, overrides)
    except ScenarioError as exc:
        assert str(path) in str(exc)


@FUZZ
@given(st.dictionaries(st.sampled_from(FIELDS), VALUES, max_size=5))
def test_any_document_gives_a_scenario_or_a_clear_error(doc):
    data = dict(BASE)
    for key, value in doc.items():  # dotted paths become nested sections
        *parents, leaf = key.split(".")
        node = data
        for p in parents:
            node = node.setdefault(p, {}) if isinstance(node.get(p, {}), dict) else node
        node[leaf] = value
    try:
        scenario_from_dict(data, "fuzz.yaml")
    except ScenarioError as exc:
        assert "fuzz.yaml" in str(exc)


def test_the_fuzzer_reaches_every_stage_section():
    assert {"navigator.type", "placer.point_subsets", "follower.tolerance_m", "start.jitter_m"} <= set(FIELDS)
    with pytest.raises(ScenarioError):
        scenario_from_dict({**BASE, "navigator": {"type": float("nan")}}, "fuzz.yaml")
