"""The learned retriever: it trains, reloads exactly, reads only pixels, and indexes memories once."""


import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nav.learned import (
    DualEncoder,
    LearnedRetriever,
    RetrieverConfig,
    SentenceEncoder,
    load_retriever,
    save_retriever,
    views_to_tensor,
)
from nav.memory import ViewMemory
from nav.retriever_data import (
    BACK_WEIGHT,
    MAP_CHANNELS,
    add_home_labels,
    build_kitchen_scenes,
    facing_scale,
    heldout_texts,
    layout_maps,
    load_scene,
    mirror_rows,
    rival_margin_scale,
)
from nav.train_retriever import MIRROR_CHANNELS, augment, batch_loss, draw, load_scenes, text_table

TINY = RetrieverConfig(image_px=48, grid_channels=8, embed_dim=32, text_hidden=64)


@pytest.fixture(scope="module")
def tiny_scenes(tmp_path_factory):
    """Two real rendered scenes of layout 0 on a coarse tour (about 20 views each)."""
    out = tmp_path_factory.mktemp("retriever_data")
    build_kitchen_scenes((0, 0, str(out), 2.0, 4, ("turn_on_microwave", "close_drawer_disambig_three")))
    return out


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("retriever") / "tiny.pt"
    save_retriever(DualEncoder(TINY).eval(), path)
    return path


def synthetic_memory(n=6, hw=(64, 64), seed=0) -> ViewMemory:
    rng = np.random.default_rng(seed)
    h, w = hw
    return ViewMemory(layout_id=0, style_id=0, task=None, seed=0, spacing_m=1.0, n_headings=4,
                      clearance_m=0.05, fixture_names=("microwave",), K=np.eye(3),
                      poses=rng.uniform(0, 3, (n, 3)), T_world_camera=np.tile(np.eye(4), (n, 1, 1)),
                      rgb=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
                      depth_m=rng.uniform(0.5, 5.0, (n, h, w)).astype(np.float32),
                      segmentation=np.full((n, h, w), -1, dtype=np.int16))


def memory_with_headings() -> ViewMemory:
    """A synthetic memory whose views 0-3 are four headings at one place (so they have neighbours)."""
    memory = synthetic_memory(n=8)
    memory.poses[:4, :2] = 1.0
    memory.poses[:4, 2] = np.arange(4) * np.pi / 2
    return memory


def test_scene_labels_come_from_ground_truth_and_no_heldout_text(tiny_scenes):
    scene = load_scene(tiny_scenes / "l0_s0_close_drawer_disambig_three_seed0.npz")
    assert scene["weight"].shape == (len(scene["texts"]), len(scene["rgb"]))
    assert not set(scene["texts"]) & heldout_texts()
    # Every side of the three drawers is queried, and some view answers each of its queries.
    sides = {"close the left drawer", "close the middle drawer", "close the right drawer"}
    assert sides <= set(scene["texts"])
    by_text = dict(zip(scene["texts"], scene["weight"], strict=True))
    left, right = by_text["close the left drawer"], by_text["close the right drawer"]
    assert (left > 0).any() and (right > 0).any()
    # The named drawer must be the largest of the three: no view is the left's and the right's answer.
    assert not ((left > 0) & (right > 0)).any()


def test_scene_files_keep_the_segmentation_for_the_augmentation_only(tiny_scenes):
    scene = load_scene(tiny_scenes / "l0_s0_turn_on_microwave_seed0.npz")
    assert scene["seg"].shape == scene["rgb"].shape[:3] and scene["seg"].dtype == np.int16
    names = [str(n) for n in scene["fixture_names"]]
    assert scene["seg"].max() < len(names) and (scene["seg"] == -1).any()
    assert (scene["seg"] == names.index(scene["meta"]["targets"][0])).any()


def test_scenes_also_hold_the_labels_with_the_arm_at_home_and_old_ones_get_them(tiny_scenes, tmp_path):
    from ovmm.world.env import make_env

    name = "l0_s0_close_drawer_disambig_three_seed0.npz"
    scene = load_scene(tiny_scenes / name)
    assert scene["weight_home"].shape == scene["weight"].shape
    assert scene["seg_home"].shape == scene["seg"].shape
    # The arm only hides: every pixel shows what the tour's view shows there, or the arm (-1).
    assert ((scene["seg_home"] == scene["seg"]) | (scene["seg_home"] == -1)).all()
    # A scene file written before the arm-home labels existed gets the same ones added in place.
    old = {k: v for k, v in np.load(tiny_scenes / name).items() if k not in ("seg_home", "weight_home")}
    np.savez_compressed(tmp_path / name, **old)
    env = make_env(0, 0)
    try:
        add_home_labels(tmp_path / name, env)
    finally:
        env.close()
    again = load_scene(tmp_path / name)
    np.testing.assert_array_equal(again["weight_home"], scene["weight_home"])
    np.testing.assert_array_equal(again["seg_home"], scene["seg_home"])
    np.testing.assert_array_equal(again["rgb"], scene["rgb"])
    assert again["texts"] == scene["texts"] and again["meta"] == scene["meta"]
    # Training on the arm-home labels reads them; a folder without them is refused, named.
    home = load_scenes(tiny_scenes, 48, label_arm="home")
    first = load_scene(sorted(tiny_scenes.glob("*.npz"))[0])
    np.testing.assert_array_equal(home[0]["weight"], first["weight_home"])
    (tmp_path / "bare").mkdir()
    np.savez_compressed(tmp_path / "bare" / name, **old)
    with pytest.raises(ValueError, match="bare.*weight_home"):
        load_scenes(tmp_path / "bare", 48, label_arm="home")
    with pytest.raises(ValueError, match=r"allowed: \['stowed', 'home'\]"):
        load_scenes(tiny_scenes, 48, label_arm="folded")


def test_dense_tours_go_to_their_own_files_and_only_the_second_stage_reads_them(tmp_path):
    from nav.retriever_data import DENSE_SUFFIX, scene_name

    out = tmp_path / "scenes"
    task = ("turn_on_microwave",)
    written = build_kitchen_scenes((0, 0, str(out), 2.0, 4, task, task, 1.5))  # 2 m tours, then 1.5 m
    plain, dense = scene_name(0, 0, task[0], 0), scene_name(0, 0, task[0], 0, dense=True)
    assert written == [f"{plain}.npz", f"{dense}.npz"] and dense == plain + DENSE_SUFFIX
    a, b = load_scene(out / f"{plain}.npz"), load_scene(out / f"{dense}.npz")
    assert a["meta"]["spacing_m"] == 2.0 and b["meta"]["spacing_m"] == 1.5
    assert len(b["rgb"]) > len(a["rgb"])  # the denser tour holds more views
    assert [s["name"] for s in load_scenes(out, 48)] == [plain, dense]
    assert [s["name"] for s in load_scenes(out, 48, dense=False)] == [plain]


def test_labels_prefer_views_that_face_the_target_front(tiny_scenes):
    from ovmm.world.kitchen import build_kitchen

    scene = load_scene(tiny_scenes / "l0_s0_turn_on_microwave_seed0.npz")
    target = str(scene["targets"][0])
    facing = build_kitchen(0, 0).fixture(target).facing_heading_rad
    scene["poses"] = np.array([[0, 0, facing], [0, 0, facing + np.pi / 4], [0, 0, facing - np.pi / 2],
                               [0, 0, facing + np.pi]])
    scale = facing_scale(scene)[0]
    np.testing.assert_allclose(scale, [1.0, 1 - 0.75 * (1 - np.cos(np.pi / 4)), BACK_WEIGHT, BACK_WEIGHT],
                               atol=1e-6)


def test_near_tie_views_no_longer_answer_a_sided_drawer_query_in_full(tiny_scenes):
    scene = load_scene(tiny_scenes / "l0_s0_close_drawer_disambig_three_seed0.npz")
    names = [str(f) for f in scene["fixture_names"]]
    texts, targets = list(scene["texts"]), [str(t) for t in scene["targets"]]
    left, middle = (texts.index(f"close the {s} drawer") for s in ("left", "middle"))
    a, b = names.index(targets[left]), names.index(targets[middle])
    # Four views of 100 pixels: left drawer alone; left 40 against middle 30 (d = 0.25);
    # a tie at 30 each; left 20 against middle 40 (the middle's view).
    seg = np.full((4, 10, 10), -1, dtype=np.int16)
    flat = seg.reshape(4, -1)
    flat[0, :40] = a
    flat[1, :40], flat[1, 40:70] = a, b
    flat[2, :30], flat[2, 30:60] = a, b
    flat[3, :20], flat[3, 20:60] = a, b
    scene["seg_home"] = seg
    scale = rival_margin_scale(scene, 0.5)
    np.testing.assert_allclose(scale[left], [1.0, 0.5, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(scale[middle], [0.0, 0.0, 0.0, 1.0], atol=1e-6)
    # Queries without rival drawers (the kitchen's one microwave) keep their labels.
    unsided = [q for q, t in enumerate(targets) if "drawer" not in t]
    assert unsided and np.all(scale[unsided] == 1.0)
    with pytest.raises(ValueError, match="margin"):
        rival_margin_scale(scene, 0.0)


def test_mirrored_views_answer_the_drawer_on_the_mirror_side(tiny_scenes):
    scene = load_scene(tiny_scenes / "l0_s0_close_drawer_disambig_three_seed0.npz")
    rows = mirror_rows(scene)
    texts = list(scene["texts"])
    left, middle, right = (texts.index(f"close the {s} drawer") for s in ("left", "middle", "right"))
    np.testing.assert_array_equal(scene["weight"][rows[left]], scene["weight"][right])
    np.testing.assert_array_equal(scene["weight"][rows[right]], scene["weight"][left])
    np.testing.assert_array_equal(scene["weight"][rows[middle]], scene["weight"][middle])
    # Unsided queries (the kitchen's one microwave) keep their own labels.
    unsided = [q for q, t in enumerate(scene["targets"]) if "drawer" not in str(t)]
    assert unsided and all(rows[q] == q for q in unsided)


def test_a_mirrored_pick_scores_flipped_views_against_the_mirrored_labels(tiny_scenes):
    torch.manual_seed(0)
    scenes = load_scenes(tiny_scenes, TINY.image_px)
    index, emb = text_table(scenes, SentenceEncoder())
    model = DualEncoder(TINY).eval()
    picks = draw(scenes, np.random.default_rng(0), 2, 16, 16, mirror_p=1.0)
    assert all(p[3] for p in picks)
    def flip(a):
        return np.ascontiguousarray(a[:, :, ::-1])  # (N, P, P, ...): the image's columns reversed

    flipped = [dict(s, rgb=flip(s["rgb"]), depth=flip(s["depth"]), seg=flip(s["seg"]),
                    weight=s["weight_mirror"]) for s in scenes]
    rng = np.random.default_rng(1)
    a = batch_loss(model, scenes, picks, index, emb, rng, train=False)
    b = batch_loss(model, flipped, [(*p[:3], False) for p in picks], index, emb, rng, train=False)
    torch.testing.assert_close(a, b)
    # The layout maps mirror too: the grid flips, and the drawer now on the left is "left".
    cells = model.grid_hw
    for s, f in zip(scenes, flipped, strict=True):
        s["maps"], s["map_mask"] = layout_maps(s, cells)
        f["maps"], f["map_mask"] = s["maps"][:, MIRROR_CHANNELS, :, ::-1].copy(), s["map_mask"]
    head = torch.nn.Conv2d(TINY.grid_channels, len(MAP_CHANNELS), 1)
    a = batch_loss(model, scenes, picks, index, emb, rng, train=False, map_head=head, map_weight=1.0)
    b = batch_loss(model, flipped, [(*p[:3], False) for p in picks], index, emb, rng, train=False,
                   map_head=head, map_weight=1.0)
    torch.testing.assert_close(a, b)
    assert MAP_CHANNELS[MIRROR_CHANNELS[MAP_CHANNELS.index("left")]] == "right"


def test_layout_maps_say_where_each_kind_and_named_drawer_lies(tiny_scenes):
    scene = load_scene(tiny_scenes / "l0_s0_close_drawer_disambig_three_seed0.npz")
    maps, mask = layout_maps(scene, (2, 2))
    assert maps.shape == (len(scene["rgb"]), len(MAP_CHANNELS), 2, 2) and mask.all()
    names = [str(n) for n in scene["fixture_names"]]
    seg = scene["seg"]
    half = seg.shape[2] // 2
    from nav.retriever_data import _named_drawers

    for side, name in _named_drawers(scene).items():
        hit = seg == names.index(name)
        # The top-left cell's share is the drawer's pixel share within that quarter of the view.
        np.testing.assert_allclose(maps[:, MAP_CHANNELS.index(side), 0, 0],
                                   hit[:, :half, :half].mean((1, 2)), atol=1e-6)
        # Every named drawer of this scene is open.
        assert (maps[:, MAP_CHANNELS.index("open drawer")] >= maps[:, MAP_CHANNELS.index(side)] - 1e-6).all()
    microwave = load_scene(tiny_scenes / "l0_s0_turn_on_microwave_seed0.npz")
    maps, mask = layout_maps(microwave, (2, 2))
    assert mask.tolist() == [1.0] * 6 + [0.0] * 3  # no drawer is named by side there
    assert maps[:, MAP_CHANNELS.index("open drawer")].max() == 0.0
    assert maps[:, MAP_CHANNELS.index("microwave")].max() > 0.0


def test_the_fast_sentence_encoder_gives_the_shipped_encoders_vectors():
    from ovmm.text import shared_encoder

    texts = ["close the middle drawer", "turn on the front left burner of the stove", "go to the sink"]
    np.testing.assert_allclose(SentenceEncoder().encode(texts), shared_encoder().encode_uncached(texts),
                               atol=1e-5)


def test_augmentation_recolours_fixtures_one_by_one_and_leaves_depth():
    x = torch.zeros(64, 4, 8, 8)
    x[:, 3] = 0.7
    seg = torch.full((64, 8, 8), -1, dtype=torch.int16)
    seg[:, :, 4:] = 0  # the right half is fixture 0
    out = augment(x, np.random.default_rng(0), seg, shift_px=0)
    torch.testing.assert_close(out[:, 3], x[:, 3])
    left, right = out[:, :3, :, :4], out[:, :3, :, 4:]
    # Within a region every pixel got the same colour; the two regions got different ones.
    assert torch.allclose(left, left[..., :1, :1].expand_as(left))
    assert torch.allclose(right, right[..., :1, :1].expand_as(right))
    assert (left[..., 0, 0] - right[..., 0, 0]).abs().max() > 0.5


def test_training_loss_falls_on_a_tiny_rendered_set(tiny_scenes):
    torch.manual_seed(0)
    scenes = load_scenes(tiny_scenes, TINY.image_px)
    from ovmm.text import shared_encoder

    index, emb = text_table(scenes, shared_encoder())
    model = DualEncoder(TINY)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    picks = draw(scenes, rng, 2, 16, 16)
    losses = []
    for _ in range(25):
        loss = batch_loss(model, scenes, picks, index, emb, rng, train=False)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]


def test_the_layout_map_loss_falls_and_leaves_the_saved_model_as_it_was(tiny_scenes, tmp_path):
    torch.manual_seed(0)
    model = DualEncoder(TINY)
    cells = model.grid_hw
    scenes = load_scenes(tiny_scenes, TINY.image_px, map_cells=cells)
    from ovmm.text import shared_encoder

    index, emb = text_table(scenes, shared_encoder())
    head = torch.nn.Conv2d(TINY.grid_channels, len(MAP_CHANNELS), 1)
    opt = torch.optim.Adam([{"params": model.parameters()}, {"params": head.parameters(), "lr": 3e-2}],
                           lr=3e-3)
    rng = np.random.default_rng(0)
    picks = draw(scenes, rng, 2, 16, 16)

    views = [(si, v) for si, v, _, _ in picks]
    x = torch.cat([views_to_tensor(scenes[si]["rgb"][v], scenes[si]["depth"][v]) for si, v in views])
    target = torch.cat([torch.from_numpy(scenes[si]["maps"][v]) for si, v in views]).mul(4.0).clamp(max=1.0)
    mask = torch.cat([torch.from_numpy(scenes[si]["map_mask"]).expand(len(v), -1) for si, v in views])

    def map_error():  # mean absolute error of the predicted cell coverage, over the defined channels
        with torch.no_grad():
            err = (torch.sigmoid(head(model.image_grid(x))) - target).abs().mean((2, 3))
        return float((err * mask).sum() / mask.sum())

    before = map_error()
    for _ in range(40):
        loss = batch_loss(model, scenes, picks, index, emb, rng, train=False, map_head=head, map_weight=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert map_error() < 0.5 * before
    # The head is a training aid: the saved weights are a plain DualEncoder.
    save_retriever(model.eval(), tmp_path / "m.pt")
    reloaded, _ = load_retriever(tmp_path / "m.pt")
    assert not any(k.startswith("map") for k in reloaded.state_dict())


def test_a_saved_model_reloads_to_identical_embeddings(tiny_weights, tmp_path):
    memory = synthetic_memory()
    a = LearnedRetriever(tiny_weights).embed_views(memory.rgb, memory.depth_m)
    model, model_id = load_retriever(tiny_weights)
    save_retriever(model, tmp_path / "again.pt")
    b = LearnedRetriever(tmp_path / "again.pt").embed_views(memory.rgb, memory.depth_m)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (len(memory), TINY.embed_dim)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)


def test_retrieval_picks_the_view_whose_embedding_matches_the_instruction(tiny_weights):
    retriever = LearnedRetriever(tiny_weights)
    memory = synthetic_memory(n=8)
    rng = np.random.default_rng(1)
    emb = rng.normal(size=(8, TINY.embed_dim)).astype(np.float32)
    emb[5] = retriever.text_embedding("turn on the microwave") * 10
    memory.embeddings[retriever.embedding_key] = emb / np.linalg.norm(emb, axis=1, keepdims=True)
    result = retriever.retrieve(memory, "turn on the microwave")
    assert result.view_index == 5 and result.backend == "learned"
    assert result.pose == memory.pose(5)


def test_a_memory_without_embeddings_gets_them_and_they_are_saved_with_it(tiny_weights, tmp_path):
    retriever = LearnedRetriever(tiny_weights)
    memory = synthetic_memory()
    assert memory.embeddings == {}
    assert retriever.prepare_memory(memory) is True
    assert retriever.prepare_memory(memory) is False  # indexed once
    memory.save(tmp_path / "mem")
    again = ViewMemory.load(tmp_path / "mem")
    np.testing.assert_array_equal(again.embeddings[retriever.embedding_key],
                                  memory.embeddings[retriever.embedding_key])
    assert retriever.prepare_memory(again) is False  # the stored ones are used, not recomputed


class _PixelsOnly:
    """A memory that refuses every ground-truth field: only RGB, depth and poses can be read."""

    def __init__(self, memory: ViewMemory):
        self._m = memory
        self.embeddings = {}

    rgb = property(lambda self: self._m.rgb)
    depth_m = property(lambda self: self._m.depth_m)

    def __len__(self):
        return len(self._m)

    def pose(self, i):
        return self._m.pose(i)

    def __getattr__(self, name):
        raise AssertionError(f"the learned retriever read memory.{name} at query time")


def test_no_ground_truth_field_is_read_at_query_time(tiny_weights):
    memory = synthetic_memory()
    result = LearnedRetriever(tiny_weights).retrieve(_PixelsOnly(memory), "close the middle drawer")
    assert 0 <= result.view_index < len(memory)


def test_a_file_that_is_not_a_retriever_is_refused_with_its_name(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"format": "moflo/1", "state_dict": {}}, path)
    with pytest.raises(ValueError, match="other.pt.*not a learned-retriever checkpoint"):
        load_retriever(path)
    with pytest.raises(FileNotFoundError, match="ovmm train retriever"):
        load_retriever(tmp_path / "missing.pt")


def test_an_episode_with_the_learned_navigator_stores_the_memory_embeddings(tmp_path, monkeypatch):
    from ovmm.records import read_records
    from ovmm.replay import replay_exact
    from ovmm.runner import run_scenario
    from ovmm.scenario import load_scenario

    monkeypatch.setenv("OVMM_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "learned.yaml"
    path.write_text("""
name: learned_nav
tasks: [turn_on_microwave]
layouts: [0]
episodes: 1
seed: 3
navigator: {type: learned, memory_spacing_m: 2.0, memory_headings: 4}
placer: {type: oracle}
follower: {type: teleport}
policy: {type: scripted_expert}
""")
    run = run_scenario(load_scenario(path), tmp_path / "run", progress=False)
    (record,) = read_records(run)
    assert record["stages"]["nav"]["type"] == "learned"
    assert isinstance(record["retrieval_success"], bool)
    (memory_dir,) = (tmp_path / "cache" / "memory").iterdir()
    stored = ViewMemory.load(memory_dir)
    assert len(stored.embeddings) == 1 and next(iter(stored.embeddings.values())).shape[0] == len(stored)
    assert replay_exact(run / "episodes" / "0000").identical


def test_training_with_the_map_loss_resumes_and_writes_a_plain_model(tiny_scenes, tmp_path):
    import json

    from nav.train_retriever import train

    kw = dict(steps_per_epoch=2, n_scenes=2, n_views=12, n_queries=8, config=TINY, eval_scenes=2,
              map_weight=1.0)
    train(tiny_scenes, tmp_path, epochs=1, **kw)
    state = torch.load(tmp_path / "train_state.pt", weights_only=True)
    assert "map_head" in state and state["epoch"] == 1
    card = train(tiny_scenes, tmp_path, epochs=2, **kw)  # resumes at epoch 1, head included
    epochs = [json.loads(line)["epoch"] for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    assert epochs == [1, 2] and card["training"]["map_weight"] == 1.0
    model, _ = load_retriever(tmp_path / "learned.pt")
    assert set(model.state_dict()) == set(DualEncoder(TINY).state_dict())


@pytest.fixture(scope="module")
def microwave_views():
    """Real frames of layout 0 from 1.2 m in front of the microwave: facing it, and turned 35 deg each way."""
    from nav.memory import ViewMemory
    from ovmm.world.env import make_env
    from ovmm.world.geometry import BasePose

    env = make_env(0, 0)
    try:
        env.reset()
        spec = env.kitchen.fixture("microwave_r1m3")
        facing = spec.facing_heading_rad
        x, y = np.asarray(spec.front_xy_m) - 1.2 * np.array([np.cos(facing), np.sin(facing)])
        poses = [BasePose(x, y, facing + d) for d in (0.0, np.radians(35), -np.radians(35))]
        frames = env.render_ego_at(poses, arm="stowed", antialias=False)
    finally:
        env.close()
    memory = ViewMemory(
        layout_id=0, style_id=0, task=None, seed=0, spacing_m=1.0, n_headings=8, clearance_m=0.05,
        fixture_names=("microwave",), K=frames[0].K.copy(), poses=np.array([p.as_array() for p in poses]),
        T_world_camera=np.array([f.T_world_camera for f in frames]),
        rgb=np.array([f.rgb for f in frames], dtype=np.uint8),
        depth_m=np.array([f.depth_m for f in frames], dtype=np.float32),
        segmentation=np.array([f.segmentation for f in frames], dtype=np.int16))
    return memory, facing


def test_the_facing_heading_of_what_a_view_looks_at_comes_from_its_depth_and_the_map(microwave_views):
    from nav.retrieval import look_at_facing_headings
    from ovmm.world.kitchen import build_kitchen

    memory, facing = microwave_views
    est = look_at_facing_headings(memory, build_kitchen(0, 0).occupancy)
    # The three views look at the same counter front, squarely or not: one facing heading.
    err = np.degrees(np.abs((est - facing + np.pi) % (2 * np.pi) - np.pi))
    assert np.all(err < 10.0), err


def test_the_front_rule_prefers_the_view_that_faces_the_surface_it_shows(tiny_weights, microwave_views):
    memory, _ = microwave_views
    plain, front = LearnedRetriever(tiny_weights), LearnedRetriever(tiny_weights, front_weight=1.0)
    emb = np.tile(plain.text_embedding("turn on the microwave"), (3, 1))
    emb[0] *= 0.99  # the squarely facing view scores a little lower on the cosine alone
    for r in (plain, front):
        memory.embeddings[r.embedding_key] = emb
    assert plain.retrieve(memory, "turn on the microwave").view_index != 0
    assert front.retrieve(memory, "turn on the microwave").view_index == 0
    scale = front.front_scale(memory)
    assert scale[0] > 0.99 and scale[1] < 0.95 and scale[2] < 0.95


class _GeometryOnly(_PixelsOnly):
    """Pixels plus the views' geometry (intrinsics, camera and base poses, which kitchen): what the
    front rule may read; the segmentation and fixture names stay refused."""

    K = property(lambda self: self._m.K)
    T_world_camera = property(lambda self: self._m.T_world_camera)
    poses = property(lambda self: self._m.poses)
    layout_id = property(lambda self: self._m.layout_id)
    style_id = property(lambda self: self._m.style_id)


def test_the_front_rule_reads_no_ground_truth_either(tiny_weights, microwave_views):
    memory, _ = microwave_views
    result = LearnedRetriever(tiny_weights, front_weight=1.0).retrieve(_GeometryOnly(memory),
                                                                       "turn on the microwave")
    assert 0 <= result.view_index < len(memory)


# -- heading context ------------------------------------------------------------------------------

def test_heading_neighbours_are_the_views_a_step_left_and_right_at_the_same_place():
    from nav.learned import heading_neighbours, mirror_neighbours

    step = np.pi / 2  # four headings
    poses = np.array([[1.0, 2.0, 0.0], [1.0, 2.0, step], [1.0, 2.0, -step], [1.0, 2.0, np.pi],
                      [3.0, 2.0, 0.0], [3.0, 2.0, -np.pi + 1e-9]])
    nbr = heading_neighbours(poses, 4)
    # Counter-clockwise (a heading step up) is what lies to the view's left.
    assert nbr[0].tolist() == [1, 2]
    assert nbr[1].tolist() == [3, 0] and nbr[3].tolist() == [2, 1]  # pi and -pi are one heading
    assert nbr[4].tolist() == [-1, -1]  # another place: only its own views count
    assert nbr[5].tolist() == [-1, -1]
    # Two steps each way: (left 1, right 1, left 2, right 2); a mirror swaps each pair.
    two = heading_neighbours(poses, 4, steps=2)
    assert two[0].tolist() == [1, 2, 3, 3]
    assert mirror_neighbours(two)[0].tolist() == [2, 1, 3, 3]
    assert mirror_neighbours(nbr)[1].tolist() == [0, 3]


def _context_copy(weights, path):
    """A context model made from ``weights`` as the second stage starts it (zero context), saved."""
    from nav.learned import with_context

    model = with_context(load_retriever(weights)[0], 1)
    save_retriever(model.eval(), path)
    return model


def test_a_context_model_starts_as_its_base_and_needs_the_neighbours(tiny_weights, tmp_path):
    from nav.learned import heading_neighbours

    memory = memory_with_headings()
    _context_copy(tiny_weights, tmp_path / "ctx.pt")
    base, ctx = LearnedRetriever(tiny_weights), LearnedRetriever(tmp_path / "ctx.pt")
    nbr = heading_neighbours(memory.poses, memory.n_headings)
    a = base.embed_views(memory.rgb, memory.depth_m)
    b = ctx.embed_views(memory.rgb, memory.depth_m, nbr)
    np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="heading neighbours"):
        ctx.embed_views(memory.rgb, memory.depth_m)
    # Once the context weights are not zero, a view's embedding changes with its neighbours'.
    model, _ = load_retriever(tmp_path / "ctx.pt")
    torch.nn.init.normal_(model.context_proj.weight, std=0.1)
    save_retriever(model, tmp_path / "ctx2.pt")
    ctx2 = LearnedRetriever(tmp_path / "ctx2.pt")
    c = ctx2.embed_views(memory.rgb, memory.depth_m, nbr)
    alone = nbr.copy()
    alone[0] = -1  # view 0 as if the tour had no other heading at its place
    d = ctx2.embed_views(memory.rgb, memory.depth_m, alone)
    assert np.abs(c[0] - d[0]).max() > 1e-3
    np.testing.assert_allclose(c[1:], d[1:], atol=1e-6)  # the other views: unchanged
    # The retriever finds the neighbours from the memory's tour poses, and the embeddings reload.
    np.testing.assert_allclose(ctx2.image_embeddings(memory), c, atol=1e-6)
    np.testing.assert_array_equal(LearnedRetriever(tmp_path / "ctx2.pt").image_embeddings(memory),
                                  ctx2.image_embeddings(memory))


def test_the_context_stage_trains_from_a_base_model_on_a_tiny_set(tiny_scenes, tiny_weights, tmp_path):
    from nav.train_retriever import train_context
    from ovmm.text import shared_encoder

    card = train_context(tiny_weights, tiny_scenes, tmp_path, epochs=3, steps_per_epoch=8, n_scenes=2,
                         n_views=16, n_queries=16, lr=3e-3, copies=1, encoder=shared_encoder())
    losses = [json.loads(line)["loss"] for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    assert losses[-1] < losses[0]
    assert card["config"]["context_steps"] == 1 and card["base"]["id"] == load_retriever(tiny_weights)[1]
    model, _ = load_retriever(tmp_path / "learned.pt")
    base, _ = load_retriever(tiny_weights)
    assert model.config.context_steps == 1 and model.context_proj.weight.abs().max() > 0
    # The image tower is the base model's, untouched.
    for name, value in base.state_dict().items():
        if name.startswith(("features.", "grid.")):
            torch.testing.assert_close(model.state_dict()[name], value)
    with pytest.raises(ValueError, match="already a context model"):
        train_context(tmp_path / "learned.pt", tiny_scenes, tmp_path / "again", epochs=1)


def test_a_context_model_with_its_own_view_scores_the_mean_of_both_cosines(tiny_scenes, tiny_weights,
                                                                            tmp_path):
    from nav.learned import heading_neighbours, neighbour_grids, with_context
    from nav.train_retriever import train_context
    from ovmm.text import shared_encoder

    base, _ = load_retriever(tiny_weights)
    start = with_context(base, 1, with_own=True).eval()
    memory = memory_with_headings()
    from nav.learned import to_model_size

    x = views_to_tensor(*to_model_size(memory.rgb, memory.depth_m, TINY.image_px))
    with torch.no_grad():
        grid = base.image_grid(x)
        nbr = neighbour_grids(grid, heading_neighbours(memory.poses, memory.n_headings))
        torch.testing.assert_close(start.embed_grid(grid, nbr), base.embed_grid(grid))  # as its base at first
    card = train_context(tiny_weights, tiny_scenes, tmp_path, epochs=2, steps_per_epoch=6, n_scenes=2,
                         n_views=16, n_queries=16, lr=3e-3, copies=1, own_weight=1.0, label_arm="home",
                         encoder=shared_encoder())
    assert card["config"]["context_with_own"] and card["training"]["own_weight"] == 1.0
    assert card["training"]["label_arm"] == "home"
    model, _ = load_retriever(tmp_path / "learned.pt")
    assert model.config.context_with_own and model.context_proj.weight.abs().max() > 0
    with torch.no_grad():
        own, context = model.embed_parts(grid, nbr)
        torch.testing.assert_close(model.embed_grid(grid, nbr), (own + context) / 2)
    a = LearnedRetriever(tmp_path / "learned.pt").image_embeddings(memory)
    np.testing.assert_array_equal(LearnedRetriever(tmp_path / "learned.pt").image_embeddings(memory), a)


def test_answers_can_be_drawn_with_their_heading_neighbours(tiny_scenes):
    from nav.learned import heading_neighbours
    from nav.train_retriever import draw

    scenes = load_scenes(tiny_scenes, TINY.image_px)
    for s in scenes:
        s["neighbours"] = heading_neighbours(s["poses"], int(s["meta"]["headings"]))
    # No random views: what is drawn is up to 3 answers and their neighbours, each once.
    picks = draw(scenes, np.random.default_rng(0), 2, 0, 8, answer_neighbours=3)
    assert picks
    for si, views, queries, _ in picks:
        labels, nbr = scenes[si]["weight"], scenes[si]["neighbours"]
        answers = [int(v) for v in views if (labels[:, v] > 0).any()]
        assert 1 <= len(answers) and len(views) == len(set(views.tolist()))
        beside = {int(n) for a in answers for n in nbr[a] if n >= 0}
        assert set(views.tolist()) <= set(answers) | beside
        assert (labels[np.ix_(queries, views)] > 0).any(1).all()  # every query answered in the draw


def test_the_score_loss_trains_the_mean_the_retriever_ranks_by(tiny_scenes, tiny_weights, tmp_path):
    from nav.learned import heading_neighbours, with_context
    from nav.train_retriever import context_loss, draw, frozen_grids, text_table, train_context
    from ovmm.text import shared_encoder

    base, _ = load_retriever(tiny_weights)
    scenes = load_scenes(tiny_scenes, TINY.image_px)
    text_index, text_emb = text_table(scenes, shared_encoder())
    rng = np.random.default_rng(0)
    for s in scenes:
        s["grids"] = frozen_grids(base, s, rng, 1)
        s["neighbours"] = heading_neighbours(s["poses"], int(s["meta"]["headings"]))
    model = with_context(base, 1, with_own=True)
    torch.nn.init.normal_(model.context_proj.weight, std=0.01)
    picks = draw(scenes, np.random.default_rng(1), 2, 16, 16)
    args = (model, scenes, picks, text_index, text_emb, np.random.default_rng(2))
    with torch.no_grad():
        both = context_loss(*args, own_weight=1.0)
        scored = context_loss(*args, own_weight=1.0, score_weight=0.5) - both
        alone = context_loss(*args, own_weight=1.0, score_weight=1.0) - both
    torch.testing.assert_close(scored, alone / 2)  # the added term is linear in its weight
    assert alone > 0
    card = train_context(tiny_weights, tiny_scenes, tmp_path, epochs=2, steps_per_epoch=6, n_scenes=2,
                         n_views=16, n_queries=16, lr=3e-3, copies=1, own_weight=1.0, score_weight=1.0,
                         answer_neighbours=4, encoder=shared_encoder())
    assert card["training"]["score_weight"] == 1.0 and card["training"]["answer_neighbours"] == 4
    with pytest.raises(ValueError, match="score_weight and answer_neighbours"):
        train_context(tiny_weights, tiny_scenes, tmp_path / "bad", epochs=1, score_weight=-1.0)


def test_one_command_trains_both_stages(tiny_scenes, tmp_path):
    from nav.train_retriever import main

    args = ["--data", str(tiny_scenes), "--out", str(tmp_path), "--epochs", "1", "--steps-per-epoch", "2",
            "--context-steps", "1", "--context-epochs", "1", "--image-px", "48", "--threads", "1",
            "--context-own-weight", "1", "--context-label-arm", "home", "--context-oblique-weight", "0.75",
            "--context-rival-margin", "0.5", "--context-views-per-scene", "1000"]
    assert main(args) == 0
    first, _ = load_retriever(tmp_path / "first_stage" / "learned.pt")
    model, _ = load_retriever(tmp_path / "learned.pt")
    assert first.config.context_steps == 0
    assert model.config.context_steps == 1 and model.config.context_with_own
    card = json.loads((tmp_path / "learned.json").read_text())
    assert card["base"]["weights"] == str(tmp_path / "first_stage" / "learned.pt")
    # The second stage's options reach it (the first stage keeps the tour's labels), and the card
    # records the command as given.
    assert (card["training"]["label_arm"], card["training"]["oblique_weight"]) == ("home", 0.75)
    assert card["training"]["rival_margin"] == 0.5 and card["training"]["views_per_scene"] == 1000
    first_card = json.loads((tmp_path / "first_stage" / "learned.json").read_text())
    assert (first_card["training"]["label_arm"], first_card["training"]["rival_margin"]) == ("stowed", 0.0)
    assert card["training"]["command"] == " ".join(["ovmm train retriever", *args])


def test_the_shipped_model_reads_context_and_keeps_the_first_stages_image_tower():
    from nav.learned import DEFAULT_WEIGHTS, EnsembleEncoder, OwnShortlist

    model, _ = load_retriever(DEFAULT_WEIGHTS)
    first, first_id = load_retriever(DEFAULT_WEIGHTS.parent / "first_stage" / "learned.pt")
    assert first.config.context_steps == 0
    assert model.config.context_steps == 1 and model.config.context_with_own
    card = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert card["base"]["id"] == first_id  # trained from the shipped first stage
    assert card["training"]["label_arm"] == "home" and card["training"]["own_weight"] > 0
    assert card["size_bytes"] == DEFAULT_WEIGHTS.stat().st_size < 20_000_000
    if "own_shortlist" in card:  # the shortlist the folds chose, around the members
        assert isinstance(model, OwnShortlist) and model.shortlist == card["own_shortlist"]["chosen"]
    members = model.members if isinstance(model, (EnsembleEncoder, OwnShortlist)) else [model]
    assert len(members) == card["training"].get("members", 1)
    for member in members:
        sd = member.state_dict()
        for name, value in first.state_dict().items():
            if name.startswith(("features.", "grid.")):  # what mobipi and the first stage's grids read
                torch.testing.assert_close(sd[name], value, rtol=0, atol=0)


def test_an_ensemble_scores_the_mean_of_its_members_and_reloads_exactly(tiny_weights, tmp_path):
    from nav.learned import EnsembleEncoder, heading_neighbours, with_context

    memory = memory_with_headings()
    base, _ = load_retriever(tiny_weights)
    paths = []
    for seed in range(3):  # second stages of one first stage: same tower, their own heads
        torch.manual_seed(seed)
        member = with_context(base, 1, with_own=True).eval()
        for name, p in member.named_parameters():
            if not name.startswith(("features.", "grid.")):
                p.data.add_(torch.randn_like(p) * 0.05)
        paths.append(tmp_path / f"m{seed}.pt")
        save_retriever(member, paths[-1])
    save_retriever(EnsembleEncoder([load_retriever(p)[0] for p in paths]), tmp_path / "ens.pt")
    ens = LearnedRetriever(tmp_path / "ens.pt")
    assert isinstance(ens.model, EnsembleEncoder) and len(ens.model.members) == 3
    # The file holds the tower once: smaller than three members' files.
    assert (tmp_path / "ens.pt").stat().st_size < 3 * paths[0].stat().st_size
    nbr = heading_neighbours(memory.poses, memory.n_headings)
    text = "close the middle drawer"
    singles = [LearnedRetriever(p) for p in paths]
    mean = np.mean([s.embed_views(memory.rgb, memory.depth_m, nbr) @ s.text_embedding(text)
                    for s in singles], 0)
    np.testing.assert_allclose(ens.image_embeddings(memory) @ ens.text_embedding(text), mean, atol=1e-5)
    # Reloaded, the same embeddings bit for bit.
    again = LearnedRetriever(tmp_path / "ens.pt")
    np.testing.assert_array_equal(again.embed_views(memory.rgb, memory.depth_m, nbr),
                                  ens.embed_views(memory.rgb, memory.depth_m, nbr))
    # Members from another first stage are refused, naming which.
    other = with_context(DualEncoder(TINY), 1, with_own=True).eval()
    with pytest.raises(ValueError, match="member 1's image tower differs"):
        EnsembleEncoder([load_retriever(paths[0])[0], other])


def test_the_context_stage_trains_an_ensemble_whose_first_member_is_the_single_model(
        tiny_scenes, tiny_weights, tmp_path):
    from nav.learned import EnsembleEncoder
    from nav.train_retriever import train_context
    from ovmm.text import shared_encoder

    kw = dict(epochs=2, steps_per_epoch=3, n_scenes=2, n_views=16, n_queries=8, copies=1, own_weight=1.0,
              encoder=shared_encoder())
    train_context(tiny_weights, tiny_scenes, tmp_path / "one", **kw)
    card = train_context(tiny_weights, tiny_scenes, tmp_path / "two", members=2, **kw)
    assert card["training"]["member_seeds"] == [0, 1]
    assert len(card["training"]["member_probe_top1_train_scenes"]) == 2
    single, _ = load_retriever(tmp_path / "one" / "learned.pt")
    ens, _ = load_retriever(tmp_path / "two" / "learned.pt")
    assert isinstance(ens, EnsembleEncoder) and len(ens.members) == 2
    for name, value in single.state_dict().items():
        torch.testing.assert_close(ens.members[0].state_dict()[name], value, rtol=0, atol=0)
    # The second member has its own heads, the same tower.
    assert not torch.equal(ens.members[1].text_proj[0].weight, single.text_proj[0].weight)
    assert ens.members[1].features is ens.members[0].features
    with pytest.raises(ValueError, match="members must be at least 1"):
        train_context(tiny_weights, tiny_scenes, tmp_path / "none", members=0, **kw)



def _synthetic_fold_records(n_views=6):
    """Two queries a scene: a neighbour's context outranks the first's answer, which the view alone
    ranks first; the second's answer is second by its own cosine and first by the mean."""
    records = []
    for k in range(4):
        own = torch.full((2, n_views), 0.1)
        ctx = torch.full((2, n_views), 0.1)
        answers = torch.zeros((2, n_views), dtype=torch.bool)
        answers[0, 1] = True
        own[0, 1], ctx[0, 1], own[0, 2], ctx[0, 2] = 0.6, 0.3, 0.2, 0.8  # means 0.45 and 0.5
        own[0, 3], ctx[0, 3] = 0.4, 0.1  # second by its own cosine, last by the mean
        answers[1, 4] = True
        own[1, 4], ctx[1, 4], own[1, 5], ctx[1, 5] = 0.5, 0.7, 0.6, 0.2  # means 0.6 and 0.4
        records.append({"own": own, "context": ctx, "answers": answers, "task": "t", "layout": k})
    return records


def test_the_own_view_shortlist_is_the_size_that_answers_most_held_out_queries():
    from nav.train_retriever import choose_shortlist, shortlist_top1

    records = _synthetic_fold_records()
    assert shortlist_top1(records, 0) == {"all": 0.5, "t": 0.5}  # the mean: a neighbour answers query 0
    assert shortlist_top1(records, 1) == {"all": 0.5, "t": 0.5}  # the view alone: query 1 is lost
    assert shortlist_top1(records, 3) == {"all": 0.5, "t": 0.5}  # three: the neighbour is back in
    size, table = choose_shortlist(records)
    assert size == 2 and table[2]["all"] == 1.0  # two views by their own cosine, then the mean
    # A tie goes to no shortlist: the plain mean.
    same = [{**r, "own": r["context"].clone()} for r in records]
    assert choose_shortlist(same)[0] == 0


def test_an_own_view_shortlist_ranks_its_views_first_and_reloads(tiny_weights, tmp_path):
    from nav.learned import EnsembleEncoder, OwnShortlist, heading_neighbours, neighbour_grids, with_context
    from nav.retrieval import parse_instruction

    memory = memory_with_headings()
    base, _ = load_retriever(tiny_weights)
    members = []
    for seed in range(2):
        torch.manual_seed(seed)
        m = with_context(base, 1, with_own=True).eval()
        torch.nn.init.normal_(m.context_proj.weight, std=0.05)
        members.append(m)
    save_retriever(EnsembleEncoder(members), tmp_path / "ens.pt")
    save_retriever(OwnShortlist(load_retriever(tmp_path / "ens.pt")[0], 3), tmp_path / "short.pt")
    text = "close the middle drawer"
    ens, short = LearnedRetriever(tmp_path / "ens.pt"), LearnedRetriever(tmp_path / "short.pt")
    assert isinstance(short.model, OwnShortlist) and short.model.shortlist == 3
    assert short.model.embed_width == 2 * 2 * TINY.embed_dim
    mean = ens.image_embeddings(memory) @ ens.text_embedding(text)
    np.testing.assert_allclose(short.image_embeddings(memory) @ short.text_embedding(text), mean, atol=1e-6)
    # The own cosine, the members' mean, from the same stored embeddings.
    sentence = torch.from_numpy(short.encoder.encode([text]))
    grids = short.view_grids(memory.rgb, memory.depth_m)
    nbr = neighbour_grids(grids, heading_neighbours(memory.poses, memory.n_headings))
    with torch.no_grad():
        own = np.mean([(m.embed_parts(grids, nbr)[0] @ m.embed_texts(sentence)[0]).numpy()
                       for m in short.model.members], 0)
    np.testing.assert_allclose(short.image_embeddings(memory) @ short.own_text_embedding(text), own,
                               atol=1e-6)
    # The three views of the highest own cosine rank first, in the mean's order; the rest follow in
    # theirs (stored embeddings of distinct views: the tiny random tower's grids are all alike).
    emb = np.random.default_rng(0).normal(size=(8, short.model.embed_width)).astype(np.float32)
    memory.embeddings[short.embedding_key] = emb
    own, mean = emb @ short.own_text_embedding(text), emb @ short.text_embedding(text)
    scores = short.score_views(memory, parse_instruction(text))
    top3 = set(np.argsort(-own)[:3].tolist())
    order = np.argsort(-scores, kind="stable").tolist()
    assert set(order[:3]) == top3
    assert order[:3] == sorted(top3, key=lambda v: -mean[v])
    assert order[3:] == sorted(set(range(8)) - top3, key=lambda v: -mean[v])
    assert np.isfinite(scores).all()
    np.testing.assert_array_equal(LearnedRetriever(tmp_path / "short.pt").score_views(
        memory, parse_instruction(text)), scores)
    with pytest.raises(ValueError, match="context model with its own view"):
        OwnShortlist(base, 3)
    with pytest.raises(ValueError, match="at least 1 view"):
        OwnShortlist(load_retriever(tmp_path / "ens.pt")[0], 0)


def test_the_context_stage_chooses_its_shortlist_on_layouts_each_fold_did_not_see(tiny_scenes, tiny_weights,
                                                                                   tmp_path):
    from nav.learned import OwnShortlist
    from nav.train_retriever import SHORTLIST_SIZES, train_context
    from ovmm.text import shared_encoder

    data = tmp_path / "data"
    data.mkdir()
    for p in Path(tiny_scenes).glob("*.npz"):
        (data / p.name).symlink_to(p)
    build_kitchen_scenes((1, 0, str(data), 2.0, 4, ("turn_on_microwave",)))  # a second layout
    kw = dict(epochs=2, steps_per_epoch=3, n_scenes=2, n_views=16, n_queries=8, copies=1, own_weight=1.0,
              encoder=shared_encoder())
    train_context(tiny_weights, data, tmp_path / "plain", **kw)
    card = train_context(tiny_weights, data, tmp_path / "short", own_shortlist=True, **kw)
    chosen = card["own_shortlist"]
    assert chosen["folds"] == [0, 1] and chosen["chosen"] in SHORTLIST_SIZES
    table = chosen["held_out_top1"]
    assert set(table) == {str(k) for k in SHORTLIST_SIZES}
    assert table[str(chosen["chosen"])]["all"] == max(t["all"] for t in table.values())
    assert {"turn_on_microwave", "close_drawer_disambig_three"} < set(table["0"])
    model, _ = load_retriever(tmp_path / "short" / "learned.pt")
    plain, _ = load_retriever(tmp_path / "plain" / "learned.pt")
    assert isinstance(model, OwnShortlist) == (chosen["chosen"] > 0)
    inner = model.inner if isinstance(model, OwnShortlist) else model
    for name, value in plain.state_dict().items():  # the ranked members are the plain run's, bit for bit
        torch.testing.assert_close(inner.state_dict()[name], value, rtol=0, atol=0)
    rows = [json.loads(line) for line in (tmp_path / "short" / "train_log.jsonl").read_text().splitlines()]
    assert {"context fold 0 epoch", "context fold 1 epoch"} <= {r["stage"] for r in rows}
    with pytest.raises(ValueError, match="own_weight > 0"):
        train_context(tiny_weights, data, tmp_path / "bad", own_shortlist=True, **{**kw, "own_weight": 0.0})
