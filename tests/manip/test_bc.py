import json
import math

import numpy as np
import pytest
import torch

from manip.bc.checkpoint import load_checkpoint, save_checkpoint
from manip.bc.config import CONFIGS, POLICY_ACTION_DIM, BCConfig, get_config
from manip.bc.data import DemoWindows, Normaliser, obs_frame, quat_to_rot6d, training_paraphrases
from manip.bc.model import BCTransformer, GMMHead
from manip.bc.train import train_policy
from manip.demos import generate_demos
from manip.obs import OBS_KEYS
from manip.policies import make_policy
from ovmm.world.tasks import TASKS

TINY = CONFIGS["tiny"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("bc") / "demos.hdf5"
    generate_demos(["close_drawer"], [0], 2, path, seed=5, progress=False)
    return path


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("bc_run")
    summary = train_policy(get_config("tiny", epochs=3), demos, out, progress=False)
    return out, summary


def _inputs(cfg, batch=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, cfg.context_frames, cfg.obs_dim, generator=g),
            torch.randn(batch, 384, generator=g))


def test_yaml_config_overrides_its_base(tmp_path):
    path = tmp_path / "small.yaml"
    path.write_text("base: tiny\nembed_dim: 16\n")
    cfg = get_config(path)
    assert cfg.name == "small" and cfg.embed_dim == 16 and cfg.num_layers == TINY.num_layers
    with pytest.raises(ValueError, match="unknown bc-transformer config"):
        get_config("nope")


def test_named_configs():
    d = CONFIGS["robomimic_default"]
    assert (d.embed_dim, d.num_layers, d.num_heads, d.dropout, d.context_frames, d.gmm_modes) == \
        (512, 6, 8, 0.1, 10, 5)
    assert CONFIGS["cpu_small"].context_frames == 10 and CONFIGS["cpu_small"].gmm_modes == 5
    # cpu_small stays on the v1 observations (so v1 checkpoints still match it); v2 adds the latch.
    assert "target_latched" not in CONFIGS["cpu_small"].obs_keys
    v2 = CONFIGS["cpu_small_v2"]
    assert v2.obs_keys == tuple(OBS_KEYS) and "target_latched" in v2.obs_keys
    assert CONFIGS["cpu_small"].model_differences(v2) == {"obs_keys": (CONFIGS["cpu_small"].obs_keys,
                                                                       v2.obs_keys)}
    assert BCConfig.from_dict(TINY.to_dict()) == TINY
    with pytest.raises(ValueError, match="bogus"):
        BCConfig.from_dict({**TINY.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="unknown observation keys"):
        get_config("tiny", obs_keys=("eef_pos_base", "rgb"))


def test_quaternion_features_ignore_the_sign():
    q = np.array([0.7, 0.7, 0.1, 0.02])
    q /= np.linalg.norm(q)
    assert np.allclose(quat_to_rot6d(q), quat_to_rot6d(-q))
    assert np.allclose(quat_to_rot6d(np.array([0.0, 0.0, 0.0, 1.0])), [1, 0, 0, 0, 1, 0])
    obs = {k: np.zeros(w) for k, w in OBS_KEYS.items()}
    obs["eef_quat_base"] = q
    rot6d = get_config("tiny", quat_as_rot6d=True)
    assert obs_frame(obs, rot6d).shape == (rot6d.obs_dim,) == (sum(OBS_KEYS.values()) + 2,)
    assert obs_frame(obs, TINY).shape == (TINY.obs_dim,) == (sum(OBS_KEYS.values()),)


def test_model_shapes():
    model = BCTransformer(TINY)
    obs, lang = _inputs(TINY)
    mean, std, logits = model(obs, lang)
    assert mean.shape == std.shape == (3, TINY.context_frames, TINY.gmm_modes, POLICY_ACTION_DIM)
    assert logits.shape == (3, TINY.context_frames, TINY.gmm_modes)
    assert (std > 0).all()
    assert model.act(obs, lang).shape == (3, POLICY_ACTION_DIM)
    assert model(obs[:, :2], lang)[0].shape[1] == 2  # a shorter context is fine
    with pytest.raises(ValueError, match="longer than"):
        model(torch.randn(1, TINY.context_frames + 1, TINY.obs_dim), lang[:1])


def test_causal():
    model = BCTransformer(TINY).eval()
    obs, lang = _inputs(TINY)
    changed = obs.clone()
    changed[:, -1] += 1.0
    with torch.no_grad():
        a, b = model(obs, lang)[0], model(changed, lang)[0]
    assert torch.allclose(a[:, :-1], b[:, :-1], atol=1e-6) and not torch.allclose(a[:, -1], b[:, -1])


def test_gmm_log_likelihood_and_sampling():
    mean = torch.tensor([[0.0, 0.0], [3.0, -3.0]])
    std = torch.tensor([[0.3, 0.5], [0.2, 0.2]])
    logits = torch.log(torch.tensor([0.8, 0.2]))
    dist = GMMHead.distribution(mean, std, logits)
    x = torch.tensor([0.5, -0.25])
    comp = [torch.distributions.Normal(mean[k], std[k]).log_prob(x).sum() for k in range(2)]
    expected = torch.logsumexp(torch.stack(comp) + torch.log(torch.tensor([0.8, 0.2])), 0)
    assert math.isclose(dist.log_prob(x).item(), expected.item(), rel_tol=1e-5)
    torch.manual_seed(0)
    samples = dist.sample((4000,))
    near_second = (samples[:, 0] > 1.5).float().mean().item()
    assert abs(near_second - 0.2) < 0.03


def test_act_takes_the_most_likely_mode_at_zero_temperature():
    model = BCTransformer(TINY).eval()
    obs, lang = _inputs(TINY)
    mean, _, logits = (x[:, -1] for x in model(obs, lang))
    k = logits.argmax(-1)
    assert torch.allclose(model.act(obs, lang), mean[torch.arange(3), k], atol=1e-5)
    g = torch.Generator().manual_seed(0)
    assert not torch.allclose(model.act(obs, lang, 1.0, g), model.act(obs, lang))


def test_training_paraphrases_fill_the_slots():
    out = training_paraphrases("turn_on_stove", "light the front left burner")
    assert len(out) == 5 and "light the front left burner" in out
    assert all("front left burner" in s for s in out)
    out = training_paraphrases("close_drawer_disambig", "close the drawer on the right")
    assert len(out) == 5
    assert {"push the right drawer closed", "push the drawer on the right shut"} <= set(out)
    heldout = "slide the drawer in"
    train = TASKS["close_drawer"].train_instructions
    assert training_paraphrases("close_drawer", heldout) == [heldout, *train]


def test_windows_pad_with_the_first_frame(demos):
    data = DemoWindows(demos, TINY, encode=lambda texts: np.ones((len(texts), 384), np.float32))
    first = int(data.start[data.train_frames[0]])
    batch = data.windows(np.array([first, first + 1]), np.random.default_rng(0))
    T = TINY.context_frames
    assert batch["obs"].shape == (2, T, TINY.obs_dim) and batch["actions"].shape == (2, T, 7)
    assert batch["mask"][0].tolist() == [False] * (T - 1) + [True]
    assert np.allclose(batch["obs"][1, : T - 1], batch["obs"][0, 0])
    assert np.abs(data.obs[data.train_frames].mean(0)).max() < 1e-2


def test_training_lowers_the_loss_and_resumes(demos, trained):
    out, summary = trained
    rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert rows[-1]["train_nll"] < rows[0]["train_nll"]
    assert summary["parameters"] > 0 and len(summary["data_sha256"]) == 64
    again = train_policy(get_config("tiny", epochs=4), demos, out, progress=False)
    assert again["resumed_from_epoch"] == 3
    assert len((out / "train_log.jsonl").read_text().splitlines()) == 4


def test_checkpoint_reloads_to_identical_outputs(tmp_path):
    torch.manual_seed(0)
    model = BCTransformer(TINY).eval()
    norm = Normaliser(np.zeros(TINY.obs_dim), np.ones(TINY.obs_dim), np.zeros(7), np.ones(7))
    save_checkpoint(tmp_path / "p.pt", model, norm, 0, "0" * 64)
    loaded, norm2, _ = load_checkpoint(tmp_path / "p.pt", "tiny")
    obs, lang = _inputs(TINY)
    with torch.no_grad():
        for a, b in zip(model(obs, lang), loaded(obs, lang), strict=True):
            assert torch.equal(a, b)
    assert np.array_equal(norm2.act_std, norm.act_std)


def test_mismatched_checkpoint_names_the_fields(trained, demos):
    out, _ = trained
    other = get_config("tiny", name="other", embed_dim=16, gmm_modes=3)
    with pytest.raises(ValueError, match=r"\['embed_dim', 'gmm_modes'\]"):
        load_checkpoint(out / "policy.pt", other)
    with pytest.raises(ValueError, match="embed_dim"):
        make_policy("bc_transformer", checkpoint=out / "policy.pt", config=other)
    with pytest.raises(ValueError, match="cannot resume.*embed_dim"):
        train_policy(other, demos, out, progress=False)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(out / "missing.pt")


def test_policy_refuses_without_checkpoint():
    with pytest.raises(ValueError, match="needs a checkpoint"):
        make_policy("bc_transformer")


def test_policy_acts_in_the_env(trained):
    from ovmm.world.env import make_env
    from ovmm.world.tasks import get_task

    out, _ = trained
    policy = make_policy("bc_transformer", checkpoint=out / "policy.pt")
    env = make_env(0, 0)
    try:
        task = get_task("close_drawer", env.kitchen)
        inst = task.sample(np.random.default_rng(0))
        env.reset()
        task.apply(env, inst)
        env.set_base_pose(task.oracle_pose(task.target_fixture(inst), inst.target_role))
        policy.reset(env, task, inst)
        for _ in range(TINY.context_frames + 2):  # past a full context
            action = policy.act(env)
            assert action.shape == (10,) and np.all(action[7:] == 0) and np.all(np.abs(action) <= 1)
            env.step(action)
        assert policy.done is False and len(policy._frames) == TINY.context_frames
    finally:
        env.close()
