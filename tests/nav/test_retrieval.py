"""Retrieval navigator tests: the target is visible from the returned pose, parsing, backends."""

import json

import numpy as np
import pytest

from nav.memory import ViewMemory, build_memory
from nav.retrieval import RETRIEVERS, RetrievalResult, make_retriever, parse_instruction
from ovmm.world.camera import is_visible
from ovmm.world.geometry import BasePose
from ovmm.world.tasks import get_task


@pytest.fixture(scope="module")
def disambig(env_cache):
    """Layout 0 with the two outer disambiguation drawers open, toured coarsely."""
    env = env_cache(0)
    memory = build_memory(0, 0, task="close_drawer_disambig", seed=0, spacing_m=1.0, n_headings=4,
                          progress=False, env=env)
    return memory, env


@pytest.fixture(scope="module")
def semantic():
    return make_retriever("semantic")


def _visible_from(env, pose: BasePose, target: str) -> bool:
    env.set_base_pose(pose)
    return is_visible(target, env.render_ego())


def test_semantic_retrieval_sees_the_target(disambig, semantic):
    memory, env = disambig
    # The tour does not move the fixtures, so the env still holds the memory's task state.
    for task_name in ("turn_on_stove", "turn_on_microwave", "turn_on_sink_faucet"):
        task = get_task(task_name, env.kitchen)
        for seed in range(2):
            inst = task.sample(np.random.default_rng(seed), "heldout" if seed else "train")
            result = semantic.retrieve(memory, inst.full_instruction)
            assert isinstance(result, RetrievalResult) and result.backend == "semantic"
            assert result.pose == memory.pose(result.view_index)
            assert result.ranking[0] == (result.view_index, result.score)
            assert len(result.ranking) == 5
            assert [s for _, s in result.ranking] == sorted((s for _, s in result.ranking), reverse=True)
            assert _visible_from(env, result.pose, inst.target), inst.full_instruction


def test_left_and_right_drawer_give_different_views_of_the_named_drawer(disambig, semantic):
    memory, env = disambig
    task = get_task("close_drawer_disambig", env.kitchen)
    named = task.named()
    views = {}
    for side, text in (("left", "close the left drawer"), ("right", "close the right drawer"),
                       ("left", "push the drawer on the left shut")):
        result = semantic.retrieve(memory, text)
        assert _visible_from(env, result.pose, named[side].name), text
        views.setdefault(side, result.view_index)
    assert views["left"] != views["right"]


def test_parsed_instruction_strips_the_grounding_phrase():
    p = parse_instruction("at the stove next to the pot, turn on the front left burner")
    assert p.task_instruction == "turn on the front left burner"
    assert p.grounding == "at the stove next to the pot"
    assert p.landmark == "pot" and p.side is None  # "front left" names a burner, not a side
    assert p.target_text == "at the stove, turn on the front left burner"
    d = parse_instruction("shut the drawer that is on the left")
    assert d.task_instruction == d.text and d.side == "left" and d.closing and d.landmark is None
    assert parse_instruction("close the drawer in the middle").side == "middle"
    assert not parse_instruction("turn on the microwave").closing


def test_result_hands_the_placer_the_task_instruction(disambig, semantic):
    memory, _ = disambig
    result = semantic.retrieve(memory, "at the stove next to the pot, light the back right burner")
    assert result.instruction == "light the back right burner"


def test_unknown_backend_lists_valid_names():
    with pytest.raises(ValueError, match=r"unknown retriever 'nope'.*\['clip', 'learned', 'semantic'\]"):
        make_retriever("nope")
    assert {"semantic", "clip"} <= set(RETRIEVERS)


def test_clip_refuses_without_weights(tmp_path):
    with pytest.raises(ValueError, match="weights_path.*no weights are downloaded"):
        make_retriever("clip")
    with pytest.raises(FileNotFoundError, match="weights_path.*missing.pt.*no weights are downloaded"):
        make_retriever("clip", weights_path=tmp_path / "missing.pt")


TINY_CLIP = {"embed_dim": 16,
             "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
             "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}


def _random_memory(n_views: int = 5) -> ViewMemory:
    rng = np.random.default_rng(0)
    h = w = 32
    return ViewMemory(layout_id=0, style_id=0, task=None, seed=0, spacing_m=1.0, n_headings=4,
                      clearance_m=0.05, fixture_names=("pot",), K=np.eye(3),
                      poses=rng.uniform(0, 3, (n_views, 3)),
                      T_world_camera=np.tile(np.eye(4), (n_views, 1, 1)),
                      rgb=rng.integers(0, 256, (n_views, h, w, 3), dtype=np.uint8),
                      depth_m=np.ones((n_views, h, w), dtype=np.float32),
                      segmentation=np.full((n_views, h, w), -1, dtype=np.int16))


def test_clip_mechanics_with_a_random_tiny_model(tmp_path):
    import open_clip
    import torch
    from PIL import Image

    config = tmp_path / "ovmm-test-tiny-clip.json"
    config.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(config)
    torch.manual_seed(0)
    reference = open_clip.create_model("ovmm-test-tiny-clip").eval()
    weights = tmp_path / "tiny_clip.pt"
    torch.save(reference.state_dict(), weights)

    retriever = make_retriever("clip", weights_path=weights, model_name="ovmm-test-tiny-clip")
    loaded = retriever.model.state_dict()
    assert all(torch.equal(v, loaded[k]) for k, v in reference.state_dict().items())

    memory = _random_memory()
    text = "at the stove next to the pot, turn on the front left burner"
    result = retriever.retrieve(memory, text, top_k=3)
    with torch.no_grad():
        pixels = torch.stack([retriever.preprocess(Image.fromarray(im)) for im in memory.rgb])
        img = reference.encode_image(pixels)
        txt = reference.encode_text(open_clip.get_tokenizer("ovmm-test-tiny-clip")([text]))
    cos = (torch.nn.functional.normalize(img, dim=-1) @ torch.nn.functional.normalize(txt, dim=-1).T)[:, 0]
    assert result.view_index == int(torch.argmax(cos))
    assert result.score == pytest.approx(float(cos.max()), abs=1e-5)
    assert [i for i, _ in result.ranking] == torch.argsort(cos, descending=True)[:3].tolist()
    assert result.backend == "clip" and result.instruction == "turn on the front left burner"
    assert result.pose == memory.pose(result.view_index)


def _two_views_of(layout: int, kind: str, first_turn_rad: float):
    """A memory of two views of ``kind``'s first fixture: view 0 turned ``first_turn_rad`` from the
    heading that faces it and showing more of it (20x20 of 32x32 pixels), view 1 facing it (12x12)."""
    from ovmm.world.kitchen import build_kitchen

    kitchen = build_kitchen(layout, 0)
    fixture = kitchen.fixtures_of(kind)[0]
    names = tuple(f.name for f in kitchen.fixtures)
    h = w = 32
    seg = np.full((2, h, w), -1, dtype=np.int16)
    seg[0, 6:26, 6:26] = names.index(fixture.name)
    seg[1, 10:22, 10:22] = names.index(fixture.name)
    facing = fixture.facing_heading_rad
    return ViewMemory(layout_id=layout, style_id=0, task=None, seed=0, spacing_m=1.0, n_headings=8,
                      clearance_m=0.05, fixture_names=names, K=np.eye(3),
                      poses=np.array([[1.0, 1.0, facing + first_turn_rad], [2.0, 2.0, facing]]),
                      T_world_camera=np.tile(np.eye(4), (2, 1, 1)),
                      rgb=np.zeros((2, h, w, 3), dtype=np.uint8),
                      depth_m=np.ones((2, h, w), dtype=np.float32), segmentation=seg)


def test_semantic_prefers_a_fixtures_front_to_its_back(semantic):
    """Two views show the microwave: one from behind (more of it in view), one facing its front."""
    from nav.retrieval import SemanticRetriever

    memory = _two_views_of(3, "microwave", np.pi)
    assert semantic.retrieve(memory, "turn on the microwave").view_index == 1
    # the rule before: every view alike
    either_side = SemanticRetriever(encoder=semantic.encoder, back_weight=1.0, oblique_weight=0.0)
    assert either_side.retrieve(memory, "turn on the microwave").view_index == 0


def test_semantic_prefers_a_view_in_front_of_the_fixture_to_one_from_the_side(semantic):
    """An open door's leaf seen face-on from the side fills more pixels than the front view does."""
    from nav.retrieval import SemanticRetriever
    from nav.settings import SemanticNavigatorSettings

    memory = _two_views_of(0, "door", np.pi / 2)
    assert semantic.retrieve(memory, "close the cabinet door").view_index == 1
    before = SemanticRetriever.from_navigator(SemanticNavigatorSettings(oblique_weight=0.0))
    assert before.retrieve(memory, "close the cabinet door").view_index == 0
