"""Text token encoders: the shipped MiniLM and the CLIP path (with a random tiny model file)."""

import json

import pytest
import torch

from moflo.config import TextConfig
from moflo.text import ClipTokenEncoder, make_text_encoder


def test_minilm_per_token_states(minilm):
    tokens, mask = minilm.encode(["close the left drawer", "turn on the front left burner of the stove"])
    assert tokens.shape == (2, 12, 384) and mask.shape == (2, 12)
    assert mask[0].sum() < mask[1].sum()  # the shorter instruction has more padding
    again, _ = minilm.encode(["close the left drawer"])
    torch.testing.assert_close(again[0], tokens[0])
    left, right = minilm.encode(["close the left drawer", "close the right drawer"])[0]
    assert (left - right).abs().max() > 0.1


def test_minilm_fast_forward_matches_the_transformers_module(minilm):
    texts = ["close the left drawer", "turn on the front left burner of the stove"]
    enc = minilm.tokenizer(texts, padding="max_length", truncation=True, max_length=minilm.max_tokens,
                           return_tensors="pt")
    with torch.no_grad():
        reference = minilm.model(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"])
    minilm._cache.clear()
    tokens, mask = minilm.encode(texts)
    assert torch.equal(mask, enc["attention_mask"].bool())
    from moflo.pointbert import INFERENCE_MATMUL_DTYPE

    tol = 1e-4 if INFERENCE_MATMUL_DTYPE == torch.float32 else 5e-2  # bf16 matmuls where supported
    torch.testing.assert_close(tokens[mask], reference.last_hidden_state[mask], atol=tol, rtol=tol)
    minilm._cache.clear()
    alone, alone_mask = minilm.encode(texts[:1])  # padded to its own length, not the batch's
    torch.testing.assert_close(alone[alone_mask], tokens[:1][mask[:1]], atol=1e-4, rtol=1e-4)


def test_clip_refuses_without_weights(tmp_path):
    with pytest.raises(FileNotFoundError, match="clip_weights_path"):
        make_text_encoder(TextConfig(encoder="clip"), None)
    with pytest.raises(FileNotFoundError, match="clip_weights_path"):
        ClipTokenEncoder("ViT-B-16", tmp_path / "missing.pt")


def test_clip_loads_a_weights_file(tmp_path):
    import open_clip

    cfg = {"embed_dim": 16,
           "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
           "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}
    (tmp_path / "moflo-test-tiny-clip.json").write_text(json.dumps(cfg))
    open_clip.add_model_config(tmp_path / "moflo-test-tiny-clip.json")
    model = open_clip.create_model("moflo-test-tiny-clip")
    torch.save(model.state_dict(), tmp_path / "tiny_clip.pt")
    enc = make_text_encoder(TextConfig(encoder="clip", clip_model_name="moflo-test-tiny-clip", dim=32,
                                       max_tokens=16), tmp_path / "tiny_clip.pt")
    tokens, mask = enc.encode(["close the drawer", "open the tap"])
    assert tokens.shape == (2, 16, 32)
    assert mask[0].sum() == 5  # start, three words, end
    # The loaded weights are the saved ones, not a fresh random init.
    torch.testing.assert_close(enc.tower.token_embedding.weight, model.token_embedding.weight)
    with pytest.raises(ValueError, match="text.dim=64"):
        make_text_encoder(TextConfig(encoder="clip", clip_model_name="moflo-test-tiny-clip", dim=64),
                          tmp_path / "tiny_clip.pt")
