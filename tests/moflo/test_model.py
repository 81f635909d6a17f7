"""The pose model: shapes per head, training behaviour, conditioning, caching and checkpoints."""

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from moflo.checkpoint import load_pose_model
from moflo.config import CONFIGS, HEAD_KINDS, MoFloConfig, get_config
from moflo.model import ObservationTokens, PoseModel, encode_observation, sinusoidal_embedding
from moflo.pose import POSE_DIM

#: Stated error bound of the overfit test: 0.05 in normalised units (about 12 cm in a 5 m room).
OVERFIT_TOLERANCE = 0.05


def _tokens(config, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    visual = torch.randn(b, config.visual.num_groups + 1, config.visual.trans_dim, generator=g)
    text = torch.randn(b, config.text.max_tokens, config.text.dim, generator=g)
    mask = torch.ones(b, config.text.max_tokens, dtype=torch.bool)
    mask[:, 5:] = False
    return ObservationTokens(visual=visual, text=text, text_mask=mask)


def _poses(b, seed):
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(b, 2, generator=g) * 1.6 - 0.8
    h = torch.rand(b, generator=g) * 6.28 - 3.14
    return torch.cat([xy, torch.cos(h)[:, None], torch.sin(h)[:, None]], 1)


def test_named_configs_construct():
    assert set(CONFIGS) >= {"paper", "cpu_small"}
    paper = get_config("paper")
    assert (paper.head.d_model, paper.head.depth, paper.head.num_heads, paper.head.ffn_mult) == (384, 8, 8, 4)
    assert paper.head.dropout == 0.1 and paper.head.flow_time_beta == (1.0, 4.0)
    assert paper.visual.num_groups + 1 == 65 and paper.visual.trans_dim == 256 and paper.text.dim == 512
    for name in CONFIGS:
        assert PoseModel(get_config(name)).kind == "moflo"
    with pytest.raises(ValueError, match="known configs"):
        get_config("huge")


def test_head_kinds_are_the_placer_names_and_earlier_names_still_load():
    from moflo.config import HeadConfig
    from moflo.placer import PLACERS

    for kind in HEAD_KINDS:
        assert kind in PLACERS and PLACERS[kind].HEAD_KIND == kind
    assert [HeadConfig(kind=k).kind for k in ("x1_flow", "gmm", "scorer")] == ["moflo", "n2m", "score_only"]
    with pytest.raises(ValueError, match="unknown head kind 'flow'"):
        HeadConfig(kind="flow")


@pytest.mark.parametrize("kind", HEAD_KINDS)
def test_every_head_trains_and_infers(tiny_config, kind):
    model = PoseModel(tiny_config.with_head(kind))
    tokens, x0, x1 = _tokens(tiny_config), _poses(3, 1), _poses(3, 2)
    label = torch.tensor([1.0, 0.0, 1.0]) if kind == "score_only" else None
    loss = model.loss(tokens, x0, x1, weight=torch.tensor([1.0, 0.3, 1.0]), label=label)
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is None for p in model.visual.parameters())  # frozen encoder
    model.eval()
    if kind in ("moflo", "velocity_flow", "regression"):
        assert model.predict(tokens, x0).shape == (3, POSE_DIM)
    elif kind == "n2m":
        samples, loglik = model.sample_gmm(tokens, x0, 7, torch.Generator().manual_seed(0))
        assert samples.shape == (3, 7, POSE_DIM) and loglik.shape == (3, 7)
    else:
        probs = model.score(tokens, x0, _poses(6, 3).reshape(3, 2, POSE_DIM))
        assert probs.shape == (3, 2) and ((probs > 0) & (probs < 1)).all()


def test_padding_tokens_are_ignored(tiny_config):
    model = PoseModel(tiny_config).eval()
    tokens, x0 = _tokens(tiny_config, 1), _poses(1, 1)
    changed = replace(tokens, text=tokens.text.clone())
    changed.text[:, 5:] = 100.0
    torch.testing.assert_close(model.predict(tokens, x0), model.predict(changed, x0))


def _fit(model, tokens, x0, x1, steps, lr=1e-3, seed=0):
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    model.train()
    for _ in range(steps):
        loss = model.loss(tokens, x0, x1, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    return model.eval()


def test_tiny_model_overfits_and_one_step_lands_near_the_target(tiny_config):
    torch.manual_seed(0)
    model = PoseModel(tiny_config)
    tokens, x0, x1 = _tokens(tiny_config, 4), _poses(4, 1), _poses(4, 2)
    _fit(model, tokens, x0, x1, steps=800)
    err = (model.predict(tokens, x0, steps=1) - x1).norm(dim=-1)
    assert err.max() < OVERFIT_TOLERANCE, err
    # Near-straight flow: ten steps agree with one.
    assert (model.predict(tokens, x0, steps=10) - x1).norm(dim=-1).max() < 2 * OVERFIT_TOLERANCE


def test_instruction_changes_the_output(tiny_config, minilm):
    torch.manual_seed(0)
    model = PoseModel(tiny_config)
    cloud = np.concatenate([np.random.default_rng(0).random((500, 3)) * 3, np.full((500, 3), 0.5)], 1)
    left = encode_observation(model, cloud, "close the left drawer", minilm)
    right = encode_observation(model, cloud, "close the right drawer", minilm)
    tokens = ObservationTokens.cat([left, right])
    x0 = _poses(1, 5).expand(2, -1)
    x1 = torch.tensor([[-0.5, 0.2, 0.0, 1.0], [0.5, 0.2, 0.0, 1.0]])
    _fit(model, tokens, x0, x1, steps=250)
    pred = model.predict(tokens, x0)
    assert (pred[0] - pred[1]).norm() > 0.5
    assert ((pred - x1).norm(dim=-1) < 0.25).all()


def test_cached_tokens_match_the_points_path(tiny_config):
    model = PoseModel(tiny_config.with_head("moflo", use_language=False)).eval()
    cloud = np.random.default_rng(1).random((400, 6)).astype(np.float32)
    cached = encode_observation(model, cloud, None, rng=np.random.default_rng(3))
    raw = encode_observation(model, cloud, None, rng=np.random.default_rng(3), cache_visual=False)
    assert cached.visual is not None and raw.points is not None
    x0 = _poses(1, 1)
    torch.testing.assert_close(model.predict(cached, x0), model.predict(raw, x0))
    tuned = PoseModel(replace(tiny_config, visual=replace(tiny_config.visual, finetune=True)))
    with pytest.raises(ValueError, match="finetune"):
        encode_observation(tuned, cloud, "x", cache_visual=True)


def test_finetune_trains_the_encoder(tiny_config):
    cfg = replace(tiny_config, visual=replace(tiny_config.visual, finetune=True))
    model = PoseModel(cfg)
    tokens = ObservationTokens(
        points=torch.rand(2, 256, 6), text=_tokens(cfg, 2).text, text_mask=_tokens(cfg, 2).text_mask
    )
    model.loss(tokens, _poses(2, 1), _poses(2, 2)).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.visual.parameters())


def test_checkpoint_round_trip(tiny_config, tmp_path):
    model = PoseModel(tiny_config.with_head("n2m")).eval()
    model.save(tmp_path / "m.pt", meta={"epoch": 1})
    loaded = load_pose_model(tmp_path / "m.pt", expected=tiny_config.with_head("n2m"))
    tokens, x0 = _tokens(tiny_config), _poses(3, 1)
    a = model.sample_gmm(tokens, x0, 5, torch.Generator().manual_seed(0))
    b = loaded.sample_gmm(tokens, x0, 5, torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, b)


def test_checkpoint_of_another_config_is_refused(tiny_config, tmp_path):
    PoseModel(tiny_config).save(tmp_path / "m.pt")
    other = replace(tiny_config, name="tiny_wide", head=replace(tiny_config.head, d_model=64))
    with pytest.raises(ValueError, match="'tiny'.*'tiny_wide'.*head.d_model: 32 \\(checkpoint\\) vs 64"):
        load_pose_model(tmp_path / "m.pt", expected=other)
    with pytest.raises(ValueError, match="'moflo' head; this needs 'score_only'"):
        load_pose_model(tmp_path / "m.pt", expected_kind="score_only")
    with pytest.raises(FileNotFoundError):
        load_pose_model(tmp_path / "none.pt")


def test_checkpoint_references_the_frozen_pointbert_by_sha256(tiny_config, tmp_path):
    from moflo.pointbert import PointBertEncoder, save_pointbert

    torch.manual_seed(1)
    save_pointbert(PointBertEncoder(tiny_config.visual), tmp_path / "pointbert.pt")
    model = PoseModel(tiny_config.with_head("n2m", use_language=False)).eval()
    model.attach_pointbert(tmp_path / "pointbert.pt")
    model.save(tmp_path / "n2m.pt")
    raw = torch.load(tmp_path / "n2m.pt", weights_only=True)
    assert not any(k.startswith("visual.") for k in raw["state_dict"])  # not duplicated
    assert raw["pointbert"]["file"] == "pointbert.pt" and len(raw["pointbert"]["sha256"]) == 64
    loaded = load_pose_model(tmp_path / "n2m.pt")
    for k, v in model.visual.state_dict().items():
        torch.testing.assert_close(loaded.visual.state_dict()[k], v)
    save_pointbert(PointBertEncoder(tiny_config.visual), tmp_path / "pointbert.pt")  # another encoder
    with pytest.raises(ValueError, match="sha256"):
        load_pose_model(tmp_path / "n2m.pt")
    (tmp_path / "pointbert.pt").unlink()
    with pytest.raises(FileNotFoundError, match="references Point-BERT"):
        load_pose_model(tmp_path / "n2m.pt", pointbert_path=tmp_path / "pointbert.pt")


def test_world_frame_checkpoints_are_refused(tiny_config, tmp_path):
    torch.save(
        {"format": "moflo-pose-model/1", "config": tiny_config.to_dict(), "state_dict": {}},
        tmp_path / "old.pt",
    )
    with pytest.raises(ValueError, match="world frame.*relative to the capture pose x0.*retrain"):
        load_pose_model(tmp_path / "old.pt")


def test_group_positions_condition_the_head(tiny_config):
    cfg = tiny_config.with_head("moflo", visual_positions=True, flow_time_zero_share=0.5)
    torch.manual_seed(0)
    model = PoseModel(cfg).eval()
    cloud = np.random.default_rng(2).random((400, 6)).astype(np.float32)
    tokens = _tokens(cfg, 1)
    pts = torch.from_numpy(cloud[:256])[None]
    with torch.no_grad():
        vis, centres = model.visual.encode_with_centres(pts)
    a = ObservationTokens(visual=vis, centres=centres, text=tokens.text, text_mask=tokens.text_mask)
    b = ObservationTokens(points=pts, text=tokens.text, text_mask=tokens.text_mask)
    x0 = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    torch.testing.assert_close(model.predict(a, x0), model.predict(b, x0))  # cached == on the fly
    moved = replace(a, centres=centres + torch.tensor([0.5, 0.0, 0.0]))
    assert (model.predict(moved, x0) - model.predict(a, x0)).abs().max() > 1e-4  # positions matter
    with pytest.raises(ValueError, match="centres"):
        model.predict(replace(a, centres=None), x0)
    # A training batch with half its flow times at 0 trains.
    model.train()
    model.loss(
        _tokens_with_centres(cfg, 4), _poses(4, 1), _poses(4, 2), generator=torch.Generator().manual_seed(0)
    ).backward()


def _tokens_with_centres(config, b):
    t = _tokens(config, b)
    return replace(t, centres=torch.randn(b, config.visual.num_groups, 3))


def test_scorer_candidates_as_query_tokens_match_one_at_a_time(tiny_config):
    model = PoseModel(tiny_config.with_head("score_only")).eval()
    tokens, x0 = _tokens(tiny_config, 2), _poses(2, 1)
    cands = _poses(10, 4).reshape(2, 5, POSE_DIM)
    together = model.score(tokens, x0, cands)
    one_by_one = torch.cat([model.score(tokens, x0, cands[:, i : i + 1]) for i in range(5)], 1)
    torch.testing.assert_close(together, one_by_one)


def test_reflow_loss_copies_a_frozen_teacher_and_is_for_the_x1_head(tiny_config):
    model = PoseModel(tiny_config)
    teacher = copy.deepcopy(model).eval()
    tokens, x0 = _tokens(tiny_config, 3), _poses(3, 1)
    model.eval()
    loss = model.reflow_loss(tokens, x0, teacher, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and loss > 0  # an untrained head is not straight
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    with pytest.raises(ValueError, match="moflo"):
        PoseModel(tiny_config.with_head("regression")).reflow_loss(tokens, x0, teacher)


def test_per_query_flow_times_match_one_query_at_a_time(tiny_config):
    model = PoseModel(tiny_config).eval()
    tokens = _tokens(tiny_config, 2)
    queries = _poses(10, 5).reshape(2, 5, POSE_DIM)
    t = torch.rand(2, 5, generator=torch.Generator().manual_seed(3))
    ctx = model.context(tokens)
    together = model.head(queries, ctx, t)
    one_by_one = torch.stack([model.head(queries[:, i], ctx, t[:, i]) for i in range(5)], 1)
    torch.testing.assert_close(together, one_by_one)


def test_time_embedding_scale_and_its_default_for_older_checkpoints():
    t = torch.tensor([0.0, 0.01, 0.5])
    torch.testing.assert_close(sinusoidal_embedding(t, 16, scale=1.0), sinusoidal_embedding(t / 1000, 16))
    cfg = get_config("cpu_small")
    assert cfg.head.time_embedding_scale == 1.0
    old = cfg.to_dict()
    del old["head"]["time_embedding_scale"]  # a checkpoint written before the field existed
    assert MoFloConfig.from_dict(old).head.time_embedding_scale == 1000.0


def test_reflow_needs_a_path_point(tiny_config):
    model = PoseModel(tiny_config).eval()
    with pytest.raises(ValueError, match="path point"):
        model.reflow_loss(_tokens(tiny_config, 3), _poses(3, 1), copy.deepcopy(model), path_points=0)


def test_source_noise_perturbs_only_training_sources(tiny_config):
    x0 = torch.tensor([[0.0, 0.0, 1.0, 0.0]]).repeat(4000, 1)
    gen = torch.Generator().manual_seed(0)
    assert torch.equal(PoseModel(tiny_config)._noisy_source(x0, gen), x0)  # 0: the paper's Dirac
    noisy_cfg = replace(
        tiny_config,
        head=replace(tiny_config.head, source_noise_m=0.5, source_noise_rad=0.2, pose_scale_m=1.0),
    )
    src = PoseModel(noisy_cfg)._noisy_source(x0, gen)
    assert src[:, :2].std(0).sub(0.5).abs().max() < 0.03  # metres at a 1 m scale
    heading = torch.atan2(src[:, 3], src[:, 2])
    assert abs(float(heading.std()) - 0.2) < 0.02
    assert torch.allclose(src[:, 2:].norm(dim=1), torch.ones(4000), atol=1e-5)  # still a unit heading


@pytest.mark.parametrize("path_points", [1, 8])
def test_reflow_brings_10_step_euler_to_the_1_step_endpoint(tiny_config, path_points):
    torch.manual_seed(0)
    model = PoseModel(tiny_config)
    teacher = copy.deepcopy(model).eval()
    tokens, x0 = _tokens(tiny_config, 8), _poses(8, 1)
    model.eval()

    def gap():
        one, ten = model.predict(tokens, x0, 1), model.predict(tokens, x0, 10)
        return float((one - ten)[:, :2].norm(dim=-1).mean())

    gap_before, one_before = gap(), model.predict(tokens, x0, 1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(150):
        loss = model.reflow_loss(tokens, x0, teacher, generator=gen, path_points=path_points)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    assert gap() < 0.2 * gap_before
    # anchored to the teacher: the 1-step prediction stays where it was
    assert float((model.predict(tokens, x0, 1) - one_before)[:, :2].norm(dim=-1).mean()) < 0.2 * gap_before


def test_reflow_anchor_weight_scales_the_anchor_term_only(tiny_config):
    torch.manual_seed(0)
    model, other = PoseModel(tiny_config).eval(), PoseModel(tiny_config).eval()
    tokens, x0 = _tokens(tiny_config, 6), _poses(6, 1)
    f0 = other.teacher_targets(tokens, x0)  # another model's targets: the anchor term is not 0

    @torch.no_grad()
    def loss(w):
        return float(model.reflow_loss(tokens, x0, f0, generator=torch.Generator().manual_seed(3),
                                       path_points=4, anchor_weight=w))

    path_only, full = loss(0.0), loss(1.0)
    assert full > path_only > 0
    assert loss(0.25) == pytest.approx(path_only + 0.25 * (full - path_only), rel=1e-5)


@pytest.mark.parametrize("time_conditioned", [True, False])
def test_block_inference_attention_equals_multihead_attention(time_conditioned):
    from moflo.model import CrossAttentionBlock

    torch.manual_seed(0)
    block = CrossAttentionBlock(32, 4, 2, 0.1, time_conditioned).eval()
    for p in block.parameters():  # non-zero AdaLN and biases, so every term counts
        torch.nn.init.normal_(p, std=0.2)
    q, ctx = torch.randn(3, 5, 32), torch.randn(3, 20, 32)
    pad = torch.zeros(3, 20, dtype=torch.bool)
    pad[0, 15:], pad[2, 9:] = True, True  # padded text tokens, one context without padding
    cond = torch.randn(3, 32) if time_conditioned else None
    for mask in (pad, torch.zeros_like(pad)):
        with torch.no_grad():
            fast = block(q, ctx, mask, cond)  # the direct path
        reference = block(q, ctx, mask, cond).detach()  # nn.MultiheadAttention (gradients on)
        assert torch.equal(fast, reference)
