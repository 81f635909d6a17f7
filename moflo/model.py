"""The MoFlo pose model: encoders' tokens, the cross-attention backbone, the five heads, checkpoints.

One pose query token (a two-layer MLP of the encoded pose) passes through ``depth`` blocks; in
each, it cross-attends to the concatenated visual and language tokens (both projected to
``d_model``, with a learned type embedding per stream) and then runs an FFN. The flow heads take
AdaLN scale/shift from a sinusoidal embedding of the flow time in every block. Head kinds:

* ``x1_flow`` (MoFlo): query ``x_t``, output ``x1_hat``; velocity ``(x1_hat - x_t) / (1 - t)``.
* ``velocity_flow``: query ``x_t``, output the velocity directly.
* ``regression``: query ``x0``, output ``x1_hat``.
* ``gmm`` (N2M): query ``x0``, output a full-covariance mixture over ``x1``.
* ``scorer``: query ``(candidate, x0)``, output a success logit.

All poses are in the encoding of :mod:`moflo.pose`. With a frozen Point-BERT the visual tokens
depend only on the observation, so :func:`encode_observation` computes them once and the model
takes them cached (:class:`ObservationTokens`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from moflo.config import MoFloConfig, config_diff
from moflo.gmm import gmm_log_prob, gmm_sample, tril_from_raw
from moflo.pointbert import PointBertEncoder, prepare_points
from moflo.pose import (
    POSE_DIM,
    euler_integrate,
    interpolate,
    regression_loss,
    sample_flow_time,
    velocity_flow_loss,
    x1_flow_loss,
    x1_to_velocity,
)

CHECKPOINT_FORMAT = "moflo-pose-model/1"


@dataclass
class ObservationTokens:
    """What the head conditions on, batched.

    Exactly one of ``visual`` (cached Point-BERT tokens, (B, G + 1, trans_dim)) and ``points``
    ((B, N, 6) clouds, encoded on the fly; needed when Point-BERT is fine-tuned) is set. ``text``
    is (B, L, text_dim) with ``text_mask`` (B, L) True on real tokens; both may be None for a
    head that does not use language.
    """

    visual: torch.Tensor | None = None
    points: torch.Tensor | None = None
    text: torch.Tensor | None = None
    text_mask: torch.Tensor | None = None

    def __post_init__(self):
        """Exactly one visual input."""
        if (self.visual is None) == (self.points is None):
            raise ValueError("ObservationTokens needs exactly one of visual tokens or points")

    @property
    def batch_size(self) -> int:
        """Batch size."""
        return (self.visual if self.visual is not None else self.points).shape[0]

    def to(self, device) -> ObservationTokens:
        """Copy to a device."""
        def mv(x):
            return None if x is None else x.to(device)
        return ObservationTokens(mv(self.visual), mv(self.points), mv(self.text), mv(self.text_mask))

    def select(self, idx) -> ObservationTokens:
        """Rows ``idx`` of every tensor."""
        def sel(x):
            return None if x is None else x[idx]
        return ObservationTokens(sel(self.visual), sel(self.points), sel(self.text), sel(self.text_mask))

    @staticmethod
    def cat(items: list[ObservationTokens]) -> ObservationTokens:
        """Concatenate along the batch."""
        def cat(name):
            parts = [getattr(it, name) for it in items]
            return None if parts[0] is None else torch.cat(parts)
        return ObservationTokens(cat("visual"), cat("points"), cat("text"), cat("text_mask"))


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """(B,) times in [0, 1] -> (B, dim) sin/cos features (times scaled by 1000, as in DiT)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = 1000.0 * t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], -1)
    return F.pad(emb, (0, dim % 2))


class CrossAttentionBlock(nn.Module):
    """Query-token block: (AdaLN-modulated) norm, cross-attention to the context, norm, FFN."""

    def __init__(self, d_model: int, num_heads: int, ffn_mult: int, dropout: float, time_conditioned: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=not time_conditioned)
        self.attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=not time_conditioned)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_mult * d_model), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(ffn_mult * d_model, d_model))
        self.drop = nn.Dropout(dropout)
        self.ada = None
        if time_conditioned:
            self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 4 * d_model))
            # Zero init: every block starts as a plain LayerNorm block (the AdaLN-Zero recipe).
            nn.init.zeros_(self.ada[1].weight)
            nn.init.zeros_(self.ada[1].bias)

    def forward(self, q, ctx, ctx_pad, cond):
        """Update the query: q (B, 1, d), ctx (B, M, d), ctx_pad (B, M) True = ignore, cond (B, d) or None."""
        h1 = self.norm1(q)
        if self.ada is not None:
            shift1, scale1, shift2, scale2 = self.ada(cond)[:, None].chunk(4, -1)
            h1 = h1 * (1 + scale1) + shift1
        a, _ = self.attn(h1, ctx, ctx, key_padding_mask=ctx_pad, need_weights=False)
        q = q + self.drop(a)
        h2 = self.norm2(q)
        if self.ada is not None:
            h2 = h2 * (1 + scale2) + shift2
        return q + self.drop(self.ffn(h2))


class PoseModel(nn.Module):
    """Point-BERT + token projections + cross-attention backbone + one head, per a config.

    Args:
        config: The model configuration (head kind included).
    """

    def __init__(self, config: MoFloConfig):
        super().__init__()
        self.config = config
        h = config.head
        d = h.d_model
        self.visual = PointBertEncoder(config.visual)
        self.visual.requires_grad_(config.visual.finetune)
        self.visual_proj = nn.Linear(config.visual.trans_dim, d)
        self.text_proj = nn.Linear(config.text.dim, d) if h.use_language else None
        self.type_embed = nn.Parameter(torch.randn(2, d) * 0.02)  # visual, language
        self.context_norm = nn.LayerNorm(d)
        query_dim = 2 * POSE_DIM if h.kind == "scorer" else POSE_DIM
        self.query_mlp = nn.Sequential(nn.Linear(query_dim, d), nn.GELU(), nn.Linear(d, d))
        self.time_mlp = (nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
                         if h.time_conditioned else None)
        self.blocks = nn.ModuleList([CrossAttentionBlock(d, h.num_heads, h.ffn_mult, h.dropout,
                                                         h.time_conditioned) for _ in range(h.depth)])
        self.out_norm = nn.LayerNorm(d)
        k = h.gmm_components
        out_dim = {"x1_flow": POSE_DIM, "velocity_flow": POSE_DIM, "regression": POSE_DIM, "scorer": 1,
                   "gmm": k * (1 + POSE_DIM + POSE_DIM * (POSE_DIM + 1) // 2)}[h.kind]
        self.out = nn.Linear(d, out_dim)
        self.train()

    @property
    def kind(self) -> str:
        """Head kind."""
        return self.config.head.kind

    def train(self, mode: bool = True) -> PoseModel:
        """Set training mode; a frozen Point-BERT stays in eval (its BatchNorm statistics are fixed)."""
        super().train(mode)
        if not self.config.visual.finetune:
            self.visual.eval()
        return self

    # -- conditioning -----------------------------------------------------------------------
    def visual_tokens(self, points: torch.Tensor) -> torch.Tensor:
        """Point-BERT tokens of (B, N, 6) clouds (no graph when the encoder is frozen)."""
        if self.config.visual.finetune:
            return self.visual(points)
        with torch.no_grad():
            return self.visual(points)

    def context(self, tokens: ObservationTokens) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected, concatenated context (B, M, d) and its padding mask (B, M), True = ignore."""
        vis = tokens.visual if tokens.visual is not None else self.visual_tokens(tokens.points)
        ctx = [self.visual_proj(vis) + self.type_embed[0]]
        pad = [torch.zeros(vis.shape[:2], dtype=torch.bool, device=vis.device)]
        if self.text_proj is not None:
            if tokens.text is None:
                raise ValueError("this head attends to language tokens but none were given")
            ctx.append(self.text_proj(tokens.text) + self.type_embed[1])
            pad.append(~tokens.text_mask.bool())
        return self.context_norm(torch.cat(ctx, 1)), torch.cat(pad, 1)

    def head(self, query: torch.Tensor, ctx: tuple[torch.Tensor, torch.Tensor],
             t: torch.Tensor | None = None) -> torch.Tensor:
        """Raw head output for (B, query_dim) queries against a context from :meth:`context`."""
        memory, pad = ctx
        cond = None
        if self.time_mlp is not None:
            if t is None:
                raise ValueError(f"the {self.kind} head needs a flow time t")
            cond = self.time_mlp(sinusoidal_embedding(t, self.config.head.d_model))
        q = self.query_mlp(query)[:, None]
        for block in self.blocks:
            q = block(q, memory, pad, cond)
        return self.out(self.out_norm(q[:, 0]))

    # -- per-kind outputs -------------------------------------------------------------------
    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx) -> torch.Tensor:
        """Velocity at (x_t, t) for the flow heads (derived from x1_hat for ``x1_flow``)."""
        out = self.head(x_t, ctx, t)
        if self.kind == "x1_flow":
            return x1_to_velocity(out, x_t, t, self.config.head.min_one_minus_t)
        return out

    def gmm_params(self, x0: torch.Tensor, ctx) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mixture (logits (B, K), means (B, K, 4), scale_tril (B, K, 4, 4)) of the ``gmm`` head."""
        h = self.config.head
        raw = self.head(x0, ctx).reshape(x0.shape[0], h.gmm_components, -1)
        logits, means = raw[..., 0], raw[..., 1:1 + POSE_DIM]
        return logits, means, tril_from_raw(raw[..., 1 + POSE_DIM:], POSE_DIM, h.gmm_min_std)

    def score_logits(self, candidates: torch.Tensor, x0: torch.Tensor, ctx) -> torch.Tensor:
        """Success logits (B, C) of the ``scorer`` head for (B, C, 4) candidates from (B, 4) poses."""
        b, c, _ = candidates.shape
        memory, pad = ctx
        flat_ctx = (memory.repeat_interleave(c, 0), pad.repeat_interleave(c, 0))
        query = torch.cat([candidates, x0[:, None].expand(-1, c, -1)], -1).reshape(b * c, -1)
        return self.head(query, flat_ctx).reshape(b, c)

    # -- training ---------------------------------------------------------------------------
    def loss(self, tokens: ObservationTokens, x0: torch.Tensor, x1: torch.Tensor,
             weight: torch.Tensor | None = None, label: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """The head kind's training loss on a batch.

        Args:
            tokens: Conditioning of the batch.
            x0: (B, 4) current (query) poses.
            x1: (B, 4) oracle target poses; for the scorer, the scored candidate poses.
            weight: (B,) per-sample weights ``w`` (1 for successful demonstrations, 0.3 otherwise
                in the paper); None means all 1.
            label: (B,) binary success labels, scorer only.
            generator: Source of the flow times.
        """
        ctx = self.context(tokens)
        h = self.config.head
        if self.kind in ("x1_flow", "velocity_flow"):
            t = sample_flow_time(x0.shape[0], h.flow_time_beta, generator).to(x0)
            out = self.head(interpolate(x0, x1, t), ctx, t)
            if self.kind == "x1_flow":
                return x1_flow_loss(out, x0, x1, t, weight, h.min_one_minus_t)
            return velocity_flow_loss(out, x0, x1, weight)
        if self.kind == "regression":
            return regression_loss(self.head(x0, ctx), x1, weight)
        if self.kind == "gmm":
            nll = -gmm_log_prob(x1, *self.gmm_params(x0, ctx))
            return nll.mean() if weight is None else (weight * nll).mean()
        if label is None:
            raise ValueError("the scorer head is trained on success labels: pass label")
        logits = self.score_logits(x1[:, None], x0, ctx)[:, 0]
        bce = F.binary_cross_entropy_with_logits(logits, label.float(), reduction="none")
        return bce.mean() if weight is None else (weight * bce).mean()

    # -- inference ----------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, tokens: ObservationTokens, x0: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """(B, 4) target poses of the flow (``steps`` Euler steps) and regression heads."""
        ctx = self.context(tokens)
        if self.kind == "regression":
            return self.head(x0, ctx)
        if self.kind not in ("x1_flow", "velocity_flow"):
            raise ValueError(f"predict() is for the flow and regression heads, not {self.kind!r}")
        return euler_integrate(lambda x, t: self.velocity(x, t, ctx), x0,
                               steps or self.config.head.euler_steps)

    @torch.no_grad()
    def sample_gmm(self, tokens: ObservationTokens, x0: torch.Tensor, n: int,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` mixture samples per row (B, n, 4) and their log-likelihoods (B, n)."""
        params = self.gmm_params(x0, self.context(tokens))
        samples = gmm_sample(n, *params, generator=generator)
        return samples, gmm_log_prob(samples, *params)

    @torch.no_grad()
    def score(self, tokens: ObservationTokens, x0: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
        """Success probabilities (B, C) of candidates (B, C, 4)."""
        return torch.sigmoid(self.score_logits(candidates, x0, self.context(tokens)))

    # -- checkpoints --------------------------------------------------------------------------
    def save(self, path: str | Path, meta: dict | None = None) -> None:
        """Save weights with the config embedded (and free-form ``meta``, e.g. training stats)."""
        torch.save({"format": CHECKPOINT_FORMAT, "config": self.config.to_dict(),
                    "state_dict": self.state_dict(), "meta": meta or {}}, path)


def load_pose_model(path: str | Path, expected: MoFloConfig | None = None,
                    expected_kind: str | None = None, device: str = "cpu") -> PoseModel:
    """Load a :meth:`PoseModel.save` checkpoint, in eval mode.

    Args:
        path: Checkpoint file.
        expected: If given, the checkpoint's config must equal it (``name`` aside).
        expected_kind: If given, the head kind the caller needs.
        device: Where to put the model.

    Raises:
        FileNotFoundError: No file at ``path``.
        ValueError: Not a pose-model checkpoint, or its config differs (the message names every
            differing field with both values and both config names).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no MoFlo checkpoint at {path}")
    raw = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a MoFlo pose-model checkpoint (format {CHECKPOINT_FORMAT!r})")
    config = MoFloConfig.from_dict(raw["config"])
    if expected is not None:
        diff = config_diff(config, expected)
        if diff:
            lines = "; ".join(f"{k}: {a!r} (checkpoint) vs {b!r} (expected)" for k, (a, b) in diff.items())
            raise ValueError(f"checkpoint {path} holds config {config.name!r}, expected config "
                             f"{expected.name!r}; differing fields: {lines}")
    if expected_kind is not None and config.head.kind != expected_kind:
        raise ValueError(f"checkpoint {path} has a {config.head.kind!r} head; this needs {expected_kind!r}")
    model = PoseModel(config)
    model.load_state_dict(raw["state_dict"])
    return model.to(device).eval()


@torch.no_grad()
def encode_observation(model: PoseModel, cloud_xyzrgb: np.ndarray, instruction: str | None,
                       text_encoder=None, rng: np.random.Generator | None = None,
                       cache_visual: bool | None = None) -> ObservationTokens:
    """Encode one (cloud, instruction) into a batch-of-one :class:`ObservationTokens`.

    Args:
        model: The pose model (its Point-BERT and sizes are used).
        cloud_xyzrgb: N x 6 back-projected cloud (``ovmm.world.camera.backproject``).
        instruction: The manipulation instruction; ignored when the head uses no language.
        text_encoder: A :mod:`moflo.text` encoder (required when the head uses language).
        rng: Draws the fixed-size point subset (default: seed 0).
        cache_visual: Store Point-BERT tokens rather than points; defaults to "when frozen".
            Caching a fine-tuned encoder's tokens is refused (they would go stale in training).
    """
    cfg = model.config
    frozen = not cfg.visual.finetune
    if cache_visual is None:
        cache_visual = frozen
    if cache_visual and not frozen:
        raise ValueError("visual.finetune=True: Point-BERT tokens change while training, pass points")
    pts = prepare_points(cloud_xyzrgb, cfg.visual.num_points, rng or np.random.default_rng(0))
    device = next(model.parameters()).device
    points = torch.from_numpy(pts)[None].to(device)
    text = mask = None
    if cfg.head.use_language:
        if text_encoder is None or instruction is None:
            raise ValueError("this head is language-conditioned: pass an instruction and a text encoder")
        text, mask = text_encoder.encode([instruction])
        text, mask = text.to(device), mask.to(device)
    if cache_visual:
        return ObservationTokens(visual=model.visual(points), text=text, text_mask=mask)
    return ObservationTokens(points=points, text=text, text_mask=mask)
