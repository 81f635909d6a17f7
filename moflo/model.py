"""The MoFlo pose model: encoders' tokens, the cross-attention backbone, the five heads, checkpoints.

One pose query token (a two-layer MLP of the encoded pose) passes through ``depth`` blocks; in
each, it cross-attends to the concatenated visual and language tokens (both projected to
``d_model``, with a learned type embedding per stream) and then runs an FFN. The flow heads take
AdaLN scale/shift from a sinusoidal embedding of the flow time in every block. Head kinds:

* ``moflo`` (MoFlo): query ``x_t``, output ``x1_hat``; velocity ``(x1_hat - x_t) / (1 - t)``.
* ``velocity_flow``: query ``x_t``, output the velocity directly.
* ``regression``: query ``x0``, output ``x1_hat``.
* ``n2m`` (N2M): query ``x0``, output a full-covariance mixture over ``x1``.
* ``score_only``: query ``(candidate, x0)``, output a success logit.

All poses are in the encoding of :mod:`moflo.pose`: relative to the capture pose ``x0`` (the
base frame the cloud was back-projected in), so ``x0`` is always the origin ``(0, 0, 1, 0)``. With a
frozen Point-BERT the visual tokens depend only on the observation, so :func:`encode_observation`
computes them once and the model takes them cached (:class:`ObservationTokens`).

Checkpoints (format ``moflo-pose-model/2``, :mod:`moflo.checkpoint`) embed the config and the
head's weights; a frozen Point-BERT loaded from a file is not copied in but referenced by file
name and sha256 (``pointbert``), and :func:`~moflo.checkpoint.load_pose_model` loads it from
beside the checkpoint (or the stated path, or ``artifacts/moflo/``), refusing a file whose sha256
differs. Format 1 (world-frame poses normalised by kitchen bounds) is refused with a message
saying so.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from moflo.checkpoint import CHECKPOINT_FORMAT
from moflo.config import MoFloConfig
from moflo.gmm import gmm_log_prob, gmm_sample, tril_from_raw
from moflo.pointbert import PointBertEncoder, load_pointbert, prepare_points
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


@dataclass
class ObservationTokens:
    """What the head conditions on, batched.

    Exactly one of ``visual`` (cached Point-BERT tokens, (B, G + 1, trans_dim)) and ``points``
    ((B, N, 6) clouds, encoded on the fly; needed when Point-BERT is fine-tuned) is set. With
    cached tokens, ``centres`` (B, G, 3) are the groups' centres in metres (capture frame), needed
    by a head with ``visual_positions``. ``text`` is (B, L, text_dim) with ``text_mask`` (B, L)
    True on real tokens; both may be None for a head that does not use language.
    """

    visual: torch.Tensor | None = None
    points: torch.Tensor | None = None
    text: torch.Tensor | None = None
    text_mask: torch.Tensor | None = None
    centres: torch.Tensor | None = None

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
        return ObservationTokens(mv(self.visual), mv(self.points), mv(self.text), mv(self.text_mask),
                                 mv(self.centres))

    def select(self, idx) -> ObservationTokens:
        """Rows ``idx`` of every tensor."""
        def sel(x):
            return None if x is None else x[idx]
        return ObservationTokens(sel(self.visual), sel(self.points), sel(self.text), sel(self.text_mask),
                                 sel(self.centres))

    @staticmethod
    def cat(items: list[ObservationTokens]) -> ObservationTokens:
        """Concatenate along the batch."""
        def cat(name):
            parts = [getattr(it, name) for it in items]
            return None if parts[0] is None else torch.cat(parts)
        return ObservationTokens(cat("visual"), cat("points"), cat("text"), cat("text_mask"), cat("centres"))


def fourier_positions(xyz: torch.Tensor, octaves: int) -> torch.Tensor:
    """(..., 3) positions (pose-scale units) -> (..., 3 + 6 * octaves) raw, sin and cos features.

    Wavelengths run from 8 units down by octaves.
    """
    freqs = (math.pi / 4) * 2.0 ** torch.arange(octaves, dtype=xyz.dtype, device=xyz.device)
    args = (xyz[..., None] * freqs).flatten(-2)
    return torch.cat([xyz, torch.sin(args), torch.cos(args)], -1)


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0,
                         scale: float = 1000.0) -> torch.Tensor:
    """(...) times in [0, 1] -> (..., dim) sin/cos features of ``scale * t`` (1000: DiT's scaling)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = scale * t.float()[..., None] * freqs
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
        """Update the queries: q (B, Q, d), ctx (B, M, d), ctx_pad (B, M) True = ignore.

        ``cond`` is (B, d) (one flow time per context), (B, Q, d) (one per query) or None.
        """
        h1 = self.norm1(q)
        if self.ada is not None:
            mod = self.ada(cond)
            shift1, scale1, shift2, scale2 = (mod[:, None] if mod.dim() == 2 else mod).chunk(4, -1)
            h1 = h1 * (1 + scale1) + shift1
        if self.training or torch.is_grad_enabled():
            a, _ = self.attn(h1, ctx, ctx, key_padding_mask=ctx_pad, need_weights=False)
        else:
            a = self._attend(h1, ctx, ctx_pad)
        q = q + self.drop(a)
        h2 = self.norm2(q)
        if self.ada is not None:
            h2 = h2 * (1 + scale2) + shift2
        return q + self.drop(self.ffn(h2))

    def _attend(self, q: torch.Tensor, ctx: torch.Tensor, ctx_pad: torch.Tensor | None) -> torch.Tensor:
        """``self.attn``'s eval-mode output, computed directly (no dropout, no weights returned).

        The same projections and scaled-dot-product attention as ``nn.MultiheadAttention``
        without its per-call argument checks and mask merging, which cost more than the
        arithmetic of a one-token query.
        """
        attn = self.attn
        b, nq, d = q.shape
        h = attn.num_heads
        w, bias = attn.in_proj_weight, attn.in_proj_bias
        qh = F.linear(q, w[:d], bias[:d]).view(b, nq, h, d // h).transpose(1, 2)
        k, v = F.linear(ctx, w[d:], bias[d:]).view(b, -1, 2, h, d // h).permute(2, 0, 3, 1, 4)
        mask = None if ctx_pad is None or not bool(ctx_pad.any()) else ~ctx_pad[:, None, None, :]
        out = F.scaled_dot_product_attention(qh, k, v, attn_mask=mask)
        return attn.out_proj(out.transpose(1, 2).reshape(b, nq, d))


#: Largest flow time of the reflow loss: the last query of a 10-step Euler integration.
REFLOW_MAX_T = 0.9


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
        self.centre_embed = None
        if h.visual_positions:
            self.centre_embed = nn.Sequential(nn.Linear(3 + 6 * h.position_frequencies, d), nn.GELU(),
                                              nn.Linear(d, d))
        query_dim = 2 * POSE_DIM if h.kind == "score_only" else POSE_DIM
        self.query_mlp = nn.Sequential(nn.Linear(query_dim, d), nn.GELU(), nn.Linear(d, d))
        self.time_mlp = (nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
                         if h.time_conditioned else None)
        self.blocks = nn.ModuleList([CrossAttentionBlock(d, h.num_heads, h.ffn_mult, h.dropout,
                                                         h.time_conditioned) for _ in range(h.depth)])
        self.out_norm = nn.LayerNorm(d)
        k = h.gmm_components
        out_dim = {"moflo": POSE_DIM, "velocity_flow": POSE_DIM, "regression": POSE_DIM, "score_only": 1,
                   "n2m": k * (1 + POSE_DIM + POSE_DIM * (POSE_DIM + 1) // 2)}[h.kind]
        self.out = nn.Linear(d, out_dim)
        #: The frozen Point-BERT's file reference (see :meth:`attach_pointbert`); None: weights embedded.
        self.pointbert_ref: dict | None = None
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
        centres = tokens.centres
        if tokens.visual is not None:
            vis = tokens.visual
        elif self.centre_embed is not None:
            with torch.set_grad_enabled(self.config.visual.finetune and torch.is_grad_enabled()):
                vis, centres = self.visual.encode_with_centres(tokens.points)
        else:
            vis = self.visual_tokens(tokens.points)
        vis_ctx = self.visual_proj(vis) + self.type_embed[0]
        if self.centre_embed is not None:
            if centres is None:
                raise ValueError("this head adds group-centre positions: cached tokens need their centres")
            # Why: the group centres sit in the capture frame, the frame of the predicted pose.
            pos = self.centre_embed(fourier_positions(centres / self.config.head.pose_scale_m,
                                                      self.config.head.position_frequencies))
            vis_ctx = torch.cat([vis_ctx[:, :1], vis_ctx[:, 1:] + pos], 1)
        ctx = [vis_ctx]
        pad = [torch.zeros(vis.shape[:2], dtype=torch.bool, device=vis.device)]
        if self.text_proj is not None:
            if tokens.text is None:
                raise ValueError("this head attends to language tokens but none were given")
            ctx.append(self.text_proj(tokens.text) + self.type_embed[1])
            pad.append(~tokens.text_mask.bool())
        return self.context_norm(torch.cat(ctx, 1)), torch.cat(pad, 1)

    def head(self, query: torch.Tensor, ctx: tuple[torch.Tensor, torch.Tensor],
             t: torch.Tensor | None = None) -> torch.Tensor:
        """Raw head output for (B, query_dim) queries against a context from :meth:`context`.

        (B, Q, query_dim) queries give (B, Q, out): queries only cross-attend to the context (no
        attention among them), so Q queries of one context are Q independent evaluations. ``t`` is
        (B,), one flow time per context, or (B, Q), one per query.
        """
        memory, pad = ctx
        cond = None
        if self.time_mlp is not None:
            if t is None:
                raise ValueError(f"the {self.kind} head needs a flow time t")
            h = self.config.head
            cond = self.time_mlp(sinusoidal_embedding(t, h.d_model, scale=h.time_embedding_scale))
        single = query.dim() == 2
        q = self.query_mlp(query[:, None] if single else query)
        for block in self.blocks:
            q = block(q, memory, pad, cond)
        out = self.out(self.out_norm(q))
        return out[:, 0] if single else out

    # -- per-kind outputs -------------------------------------------------------------------
    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx) -> torch.Tensor:
        """Velocity at (x_t, t) for the flow heads (derived from x1_hat for ``moflo``)."""
        out = self.head(x_t, ctx, t)
        if self.kind == "moflo":
            return x1_to_velocity(out, x_t, t, self.config.head.min_one_minus_t)
        return out

    def gmm_params(self, x0: torch.Tensor, ctx) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mixture (logits (B, K), means (B, K, 4), scale_tril (B, K, 4, 4)) of the ``n2m`` head."""
        h = self.config.head
        raw = self.head(x0, ctx).reshape(x0.shape[0], h.gmm_components, -1)
        logits, means = raw[..., 0], raw[..., 1:1 + POSE_DIM]
        return logits, means, tril_from_raw(raw[..., 1 + POSE_DIM:], POSE_DIM, h.gmm_min_std)

    def score_logits(self, candidates: torch.Tensor, x0: torch.Tensor, ctx) -> torch.Tensor:
        """Success logits (B, C) of the ``score_only`` head for (B, C, 4) candidates from (B, 4) poses."""
        c = candidates.shape[1]
        # All C candidates as C query tokens of their own context (not C copies of the context).
        query = torch.cat([candidates, x0[:, None].expand(-1, c, -1)], -1)
        return self.head(query, ctx)[..., 0]

    # -- training ---------------------------------------------------------------------------
    def _noisy_source(self, x0: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """Training sources: ``x0`` composed with a Gaussian offset (``head.source_noise_*``)."""
        h = self.config.head
        if h.source_noise_m <= 0 and h.source_noise_rad <= 0:
            return x0
        n = x0.shape[0]
        dxy = torch.randn(n, 2, generator=generator).to(x0) * (h.source_noise_m / h.pose_scale_m)
        dh = torch.randn(n, generator=generator).to(x0) * h.source_noise_rad
        # x0 o offset, in the encoding (positions in pose_scale_m units, heading as cos/sin).
        c, s = x0[:, 2], x0[:, 3]
        xy = x0[:, :2] + torch.stack([c * dxy[:, 0] - s * dxy[:, 1], s * dxy[:, 0] + c * dxy[:, 1]], -1)
        cd, sd = torch.cos(dh), torch.sin(dh)
        return torch.cat([xy, torch.stack([c * cd - s * sd, s * cd + c * sd], -1)], -1)

    def reflow_loss(self, tokens: ObservationTokens, x0: torch.Tensor, teacher: PoseModel | torch.Tensor,
                    weight: torch.Tensor | None = None,
                    generator: torch.Generator | None = None, path_points: int = 1,
                    anchor_weight: float = 1.0) -> torch.Tensor:
        """Reflow, a project addition after the paper's training: straighten the flow's 1-step paths.

        Two squared endpoint errors per coupling: the anchor, the head at (x0, t = 0) against the
        frozen ``teacher``'s 1-step prediction ``f0``; and the path, the head at ``path_points``
        times ``t = 0.9 sqrt(u)`` on the straight path ``(1 - t) x0 + t a`` from ``x0`` to its own
        (detached) t = 0 prediction ``a``, against ``a`` (the mean over the path points). K-step
        Euler queries exactly that path when every step agrees (its last query at t = 1 - 1/K),
        so 10 steps land where 1 step does, and the anchor keeps 1 step the teacher's: rectified
        flow's reflow (Liu et al., 2022) with the x1-prediction head, on the student's own path.
        The path is the student's own (to ``a``, not to ``f0``: on ``f0``'s path the query would
        give ``f0`` away, which the head's own path at inference does not), and the errors are
        endpoint errors (velocity errors weigh 1 / (1 - t)^2). Why this design, with the pilots'
        figures: ``docs/experiments.md``, "Why the shipped training settings". The path points go
        through the head as one
        (B, path_points) query batch, so the context is projected once for them. ``teacher`` may
        be given as its (B, 4) ``f0`` already (:meth:`teacher_targets`): it is frozen, so a
        training computes them once rather than every step. ``anchor_weight`` scales the anchor
        term: below 1 the 1-step prediction may leave the teacher's for a straighter path.
        """
        if self.kind != "moflo":
            raise ValueError(f"reflow is for the moflo head, not {self.kind!r}")
        if path_points < 1:
            raise ValueError(f"reflow needs at least one path point, got path_points={path_points}")
        n = x0.shape[0]
        f0 = teacher if isinstance(teacher, torch.Tensor) else teacher.teacher_targets(tokens, x0)
        ctx = self.context(tokens)
        anchor = self.head(x0, ctx, torch.zeros(n).to(x0))
        a = anchor.detach()
        # density rising linearly towards REFLOW_MAX_T: the head drifts most at late times
        t = REFLOW_MAX_T * torch.rand(n, path_points, generator=generator).to(x0).sqrt()
        path = self.head(interpolate(x0[:, None], a[:, None], t), ctx, t)
        err = anchor_weight * ((anchor - f0) ** 2).sum(-1) + ((path - a[:, None]) ** 2).sum(-1).mean(1)
        return err.mean() if weight is None else (weight * err).mean()

    @torch.no_grad()
    def teacher_targets(self, tokens: ObservationTokens, x0: torch.Tensor) -> torch.Tensor:
        """(B, 4) raw t = 0 endpoint predictions from ``x0``: the ``f0`` of :meth:`reflow_loss`."""
        return self.head(x0, self.context(tokens), torch.zeros(x0.shape[0]).to(x0))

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
        if self.kind in ("moflo", "velocity_flow"):
            t = sample_flow_time(x0.shape[0], h.flow_time_beta, generator).to(x0)
            if h.flow_time_zero_share > 0:
                zero = torch.rand(x0.shape[0], generator=generator) < h.flow_time_zero_share
                t = torch.where(zero.to(t.device), torch.zeros_like(t), t)
            source = self._noisy_source(x0, generator)
            out = self.head(interpolate(source, x1, t), ctx, t)
            if self.kind != "moflo":
                return velocity_flow_loss(out, source, x1, weight)
            return x1_flow_loss(out, source, x1, t, weight, h.min_one_minus_t)
        if self.kind == "regression":
            return regression_loss(self.head(x0, ctx), x1, weight)
        if self.kind == "n2m":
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
        if self.kind not in ("moflo", "velocity_flow"):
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
    def attach_pointbert(self, path: str | Path) -> dict:
        """Load the frozen Point-BERT from ``path`` and remember it (file name, path, sha256).

        Checkpoints of a model with a remembered, frozen Point-BERT reference that file instead of
        copying its weights. Returns :func:`~moflo.pointbert.load_pointbert`'s report.
        """
        from ovmm.files import file_sha256

        report = load_pointbert(self.visual, path)
        self.pointbert_ref = None if self.config.visual.finetune else {
            "file": Path(path).name, "path": str(path), "sha256": file_sha256(path)}
        return report

    def checkpoint_dict(self, meta: dict | None = None) -> dict:
        """What :meth:`save` writes: format, config, weights (less a referenced Point-BERT), meta."""
        ref = self.pointbert_ref
        sd = self.state_dict()
        if ref is not None:  # why: six n2m models and the rest would each carry the same frozen encoder
            sd = {k: v for k, v in sd.items() if not k.startswith("visual.")}
        return {"format": CHECKPOINT_FORMAT, "config": self.config.to_dict(), "state_dict": sd,
                "pointbert": ref, "meta": meta or {}}

    def save(self, path: str | Path, meta: dict | None = None) -> None:
        """Save weights with the config embedded (and free-form ``meta``, e.g. training stats)."""
        torch.save(self.checkpoint_dict(meta), path)


@torch.no_grad()
def encode_observation(model: PoseModel, cloud_xyzrgb: np.ndarray, instruction: str | None,
                       text_encoder=None, rng: np.random.Generator | None = None,
                       cache_visual: bool | None = None, timings: dict | None = None,
                       points_prepared: bool = False) -> ObservationTokens:
    """Encode one (cloud, instruction) into a batch-of-one :class:`ObservationTokens`.

    Prepared points of shape (K, N, 6), K subsets of one observation, give a batch of K sharing
    the instruction's encoding.

    Args:
        model: The pose model (its Point-BERT and sizes are used).
        cloud_xyzrgb: N x 6 back-projected cloud (``ovmm.world.camera.backproject``).
        instruction: The manipulation instruction; ignored when the head uses no language.
        text_encoder: A :mod:`moflo.text` encoder (required when the head uses language).
        rng: Draws the fixed-size point subset (default: seed 0).
        cache_visual: Store Point-BERT tokens rather than points; defaults to "when frozen".
            Caching a fine-tuned encoder's tokens is refused (they would go stale in training).
        timings: If given, receives the milliseconds of ``points``, ``text`` and ``pointbert``.
        points_prepared: ``cloud_xyzrgb`` already is the fixed-size subset (e.g. from
            :func:`moflo.placer.sampled_cloud`), or K of them: use it as it is, without drawing again.
    """
    t0 = time.perf_counter()
    cfg = model.config
    frozen = not cfg.visual.finetune
    if cache_visual is None:
        cache_visual = frozen
    if cache_visual and not frozen:
        raise ValueError("visual.finetune=True: Point-BERT tokens change while training, pass points")
    if points_prepared:
        pts = np.asarray(cloud_xyzrgb, dtype=np.float32)
        if pts.shape[-2:] != (cfg.visual.num_points, 6) or pts.ndim not in (2, 3):
            raise ValueError(f"prepared points must be ({cfg.visual.num_points}, 6) or (K, "
                             f"{cfg.visual.num_points}, 6), got {pts.shape}")
    else:
        pts = prepare_points(cloud_xyzrgb, cfg.visual.num_points, rng or np.random.default_rng(0))
    device = next(model.parameters()).device
    points = torch.from_numpy(pts).to(device)
    if points.dim() == 2:
        points = points[None]
    t1 = time.perf_counter()
    text = mask = None
    if cfg.head.use_language:
        if text_encoder is None or instruction is None:
            raise ValueError("this head is language-conditioned: pass an instruction and a text encoder")
        text, mask = text_encoder.encode([instruction])
        k = points.shape[0]  # K subsets of one observation share the instruction's tokens
        text, mask = text.to(device).expand(k, -1, -1), mask.to(device).expand(k, -1)
    t2 = time.perf_counter()
    out = ObservationTokens(points=points, text=text, text_mask=mask)
    if cache_visual:
        visual, centres = model.visual.encode_with_centres(points)
        out = ObservationTokens(visual=visual, text=text, text_mask=mask, centres=centres)
    if timings is not None:
        timings.update(points=1e3 * (t1 - t0), text=1e3 * (t2 - t1),
                       pointbert=1e3 * (time.perf_counter() - t2))
    return out
