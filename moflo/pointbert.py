"""Point-BERT visual encoder over ego point clouds, its checkpoints and a masked-point pretext task.

The encoder follows Point-BERT (Yu et al., 2022): farthest-point sampling picks group centres,
each centre takes its k nearest neighbours, a mini-PointNet embeds each group (xyz relative to
the centre, optionally rgb), and a transformer with a learned cls token runs over the group
tokens with a positional MLP of the centres added before every block. It returns all
``num_groups + 1`` tokens (the cls token first), final-normalised.

Submodule names match the official implementation's, so its checkpoints map key for key (the
``module.`` / ``transformer_q.`` / ``base_model.`` prefixes are stripped and its classification
and pretraining heads ignored). Official weights are xyz-only; loading them into a 6-channel
(xyz + rgb) encoder zero-initialises the rgb input weights, so the colour channels start inert.

:class:`MaskedPointPretrainer` is the pretext task for pretraining on the project's own rendered
clouds: a share of groups is hidden from the encoder and a light decoder reconstructs their
points, scored by the Chamfer distance (Point-MAE's form of masked point modelling).
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from moflo.config import PointBertConfig, flatten
from ovmm.safe_load import load_weights_only

CHECKPOINT_FORMAT = "moflo-pointbert/1"


def _bf16_default() -> bool:
    """bfloat16 inference matmuls by default where the CPU has native bf16 (AVX512-BF16 / AMX)."""
    if os.environ.get("MOFLO_BF16_MATMUL", "1") == "0":
        return False
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


#: Dtype of the big matmuls of the no-grad inference paths (PointNet here, MiniLM in
#: :mod:`moflo.text`); inputs are cast per matmul and results come back float32, so norms and
#: softmax stay float32. Why: on bf16 hardware these run 2.5-7x faster for ~0.3 % relative error
#: per matmul. Set ``MOFLO_BF16_MATMUL=0`` (before import) or assign ``torch.float32`` to disable.
INFERENCE_MATMUL_DTYPE = torch.bfloat16 if _bf16_default() else torch.float32


def inference_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                     dtype: torch.dtype | None = None) -> torch.Tensor:
    """``F.linear`` in ``dtype`` (default :data:`INFERENCE_MATMUL_DTYPE`), result float32 (inference only)."""
    dt = INFERENCE_MATMUL_DTYPE if dtype is None else dtype
    if dt == torch.float32:
        return F.linear(x, weight.float(), bias)
    out = F.linear(x.to(dt), weight.to(dt))
    return out.float() if bias is None else out.float() + bias
#: Prefixes of official Point-BERT checkpoints' encoder keys; keys under other heads are ignored.
_OFFICIAL_PREFIXES = ("transformer_q.", "base_model.")
_OFFICIAL_IGNORED = ("cls_head", "cls_head_finetune", "lm_head", "mask_token", "dvae", "transformer_k",
                     "queue", "decoder", "increase_dim", "cls_token_k")


def farthest_point_sample(xyz: torch.Tensor, n_samples: int) -> torch.Tensor:
    """Indices (B, n_samples) of farthest-point samples, starting from point 0 (deterministic)."""
    if xyz.device.type == "cpu" and not xyz.requires_grad:
        # Why: 64 sequential steps of tiny torch ops cost ~4x their numpy equivalent on one core.
        return torch.from_numpy(_fps_numpy(xyz.detach().numpy(), n_samples))
    return _fps_torch(xyz, n_samples)


def _fps_torch(xyz: torch.Tensor, n_samples: int) -> torch.Tensor:
    """The batched torch form of :func:`farthest_point_sample` (any device)."""
    b, n, _ = xyz.shape
    idx = torch.zeros(b, n_samples, dtype=torch.long, device=xyz.device)
    dist = torch.full((b, n), float("inf"), device=xyz.device, dtype=xyz.dtype)
    farthest = torch.zeros(b, dtype=torch.long, device=xyz.device)
    rows = torch.arange(b, device=xyz.device)
    for i in range(n_samples):
        idx[:, i] = farthest
        d = ((xyz - xyz[rows, farthest][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        farthest = dist.argmax(-1)
    return idx


def _fps_numpy(pts: np.ndarray, n_samples: int) -> np.ndarray:
    """Farthest-point sampling of (B, N, 3) clouds, the same steps as the torch path.

    The coordinates are split into three contiguous (B, N) arrays and every step writes into
    preallocated buffers: the squared distance is ``dx*dx + dy*dy + dz*dz`` in that order, as
    before, so the picks are unchanged, and the B clouds advance together (one subset costs
    about 1.7 ms, eight about 4 ms, on one AVX2 core).
    """
    b, m, _ = pts.shape
    x, y, z = (np.ascontiguousarray(pts[..., j]) for j in range(3))
    dist = np.full((b, m), np.inf, dtype=pts.dtype)
    idx = np.zeros((b, n_samples), dtype=np.int64)
    far = np.zeros(b, dtype=np.int64)
    rows = np.arange(b)
    d, e = np.empty((b, m), dtype=pts.dtype), np.empty((b, m), dtype=pts.dtype)
    for i in range(n_samples):
        idx[:, i] = far
        np.subtract(x, x[rows, far][:, None], out=d)
        np.multiply(d, d, out=d)
        for c in (y, z):
            np.subtract(c, c[rows, far][:, None], out=e)
            np.multiply(e, e, out=e)
            d += e
        np.minimum(dist, d, out=dist)
        far = dist.argmax(1)
    return idx


def group_centres(points: torch.Tensor, config: PointBertConfig) -> torch.Tensor:
    """(B, num_groups, 3) group centres of (B, N, >=3) clouds in metres, as the encoder picks them.

    Computed exactly as :meth:`PointBertEncoder.encode_with_centres` does (same scaling, same FPS).
    """
    xyz = points[..., :3] / config.xyz_scale_m
    return _gather(xyz, farthest_point_sample(xyz, config.num_groups)) * config.xyz_scale_m


def knn_indices(xyz: torch.Tensor, centres: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, G, k) of each centre's k nearest points."""
    return torch.cdist(centres, xyz).topk(k, dim=-1, largest=False).indices


def _gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of points (B, N, C) at idx (B, ...) -> (B, ..., C)."""
    b = points.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, points.shape[-1]))
    return out.reshape(*idx.shape, points.shape[-1])


class MiniPointNet(nn.Module):
    """Per-group PointNet: shared MLP, max-pool, concat the pooled feature, MLP, max-pool.

    Widths are (128, 256, 512) for ``out_dim == 256`` as in Point-BERT, scaled with ``out_dim``.
    """

    def __init__(self, in_channels: int, out_dim: int):
        super().__init__()
        h1, h2 = out_dim // 2, out_dim
        self.first_conv = nn.Sequential(nn.Conv1d(in_channels, h1, 1), nn.BatchNorm1d(h1),
                                        nn.ReLU(inplace=True), nn.Conv1d(h1, h2, 1))
        self.second_conv = nn.Sequential(nn.Conv1d(2 * h2, 2 * h2, 1), nn.BatchNorm1d(2 * h2),
                                         nn.ReLU(inplace=True), nn.Conv1d(2 * h2, out_dim, 1))

    def forward(self, groups: torch.Tensor) -> torch.Tensor:
        """(B, G, k, C) group features -> (B, G, out_dim)."""
        if not self.training and not torch.is_grad_enabled():
            return self._inference(groups)
        b, g, k, c = groups.shape
        x = self.first_conv(groups.reshape(b * g, k, c).transpose(1, 2))
        pooled = x.max(-1, keepdim=True).values
        x = self.second_conv(torch.cat([pooled.expand(-1, -1, k), x], dim=1))
        return x.max(-1).values.reshape(b, g, -1)


    def _inference(self, groups: torch.Tensor) -> torch.Tensor:
        """The eval-mode forward as matmuls (same output up to rounding, about 2.5x faster).

        BatchNorm is folded into the convolutions; the pooled half of the second layer's input
        is multiplied once per group instead of once per point; and since nothing nonlinear lies
        between the first block's last convolution and the second block's first, the per-point
        half of the second layer reads the first block's hidden layer through their product
        (h1 -> 2 h2 instead of h2 -> 2 h2: a fifth of the encoder's multiply-adds).
        """
        b, g, k, c = groups.shape
        w1, b1 = _fold(self.first_conv[0], self.first_conv[1])
        w3, b3 = _fold(self.second_conv[0], self.second_conv[1])
        conv2, conv4 = self.first_conv[3], self.second_conv[3]
        h2 = conv2.out_channels
        w2, w3_point = conv2.weight[:, :, 0], w3[:, h2:]
        x = F.relu(F.linear(groups.reshape(-1, c), w1, b1))
        f = inference_linear(x, w2, conv2.bias).view(b * g, k, h2)
        # amax, not max().values: without the indices the reduction is ~10x faster on one core.
        per_group = F.linear(f.amax(1), w3[:, :h2], b3 + w3_point @ conv2.bias)[:, None]
        y = inference_linear(x, w3_point @ w2).view(b * g, k, -1)
        y = y.add_(per_group).relu_()  # in place: fresh 2 MB buffers cost
        out = inference_linear(y, conv4.weight[:, :, 0]).amax(1) + conv4.bias
        return out.reshape(b, g, -1)


def _fold(conv: nn.Conv1d, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight (out, in), bias) of a kernel-1 conv followed by an eval-mode BatchNorm."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return conv.weight[:, :, 0] * scale[:, None], (conv.bias - bn.running_mean) * scale + bn.bias


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (no qkv bias, as in Point-BERT)."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, dim) -> (B, N, dim)."""
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    """Transformer FFN (fc1, GELU, fc2)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the FFN."""
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block."""
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class TransformerEncoder(nn.Module):
    """Blocks with the positional embedding re-added before each one (Point-BERT's scheme)."""

    def __init__(self, dim: int, depth: int, num_heads: int):
        super().__init__()
        self.blocks = nn.ModuleList([Block(dim, num_heads) for _ in range(depth)])

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Run every block on ``x + pos``."""
        for block in self.blocks:
            x = block(x + pos)
        return x


class PointBertEncoder(nn.Module):
    """Point-BERT over an (B, N, 6) cloud: xyz in the base frame (metres), rgb in [0, 1].

    Args:
        config: Sizes and whether the encoder is fine-tuned.
    """

    def __init__(self, config: PointBertConfig):
        super().__init__()
        if config.in_channels not in (3, 6):
            raise ValueError(f"in_channels must be 3 (xyz) or 6 (xyz + rgb), got {config.in_channels}")
        self.config = config
        d = config.trans_dim
        self.encoder = MiniPointNet(config.in_channels, config.encoder_dim)
        self.reduce_dim = nn.Linear(config.encoder_dim, d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.cls_pos = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.pos_embed = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, d))
        self.blocks = TransformerEncoder(d, config.depth, config.num_heads)
        self.norm = nn.LayerNorm(d)

    @property
    def num_tokens(self) -> int:
        """Tokens per cloud: one per group plus the cls token."""
        return self.config.num_groups + 1

    def group(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Split clouds into groups.

        Returns:
            (features (B, G, k, C), centres (B, G, 3), relative xyz (B, G, k, 3)); coordinates are
            scaled by ``1 / xyz_scale_m``.
        """
        c = self.config
        if points.shape[1] < c.group_size:
            raise ValueError(f"cloud has {points.shape[1]} points, fewer than group_size {c.group_size}")
        xyz = points[..., :3] / c.xyz_scale_m
        centres = _gather(xyz, farthest_point_sample(xyz, c.num_groups))
        idx = knn_indices(xyz, centres, c.group_size)
        rel = _gather(xyz, idx) - centres[:, :, None]
        feats = rel if c.in_channels == 3 else torch.cat([rel, _gather(points[..., 3:6], idx)], -1)
        return feats, centres, rel

    def encode_groups(self, tokens: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """Run the transformer over (B, G', D) group tokens with the cls token prepended."""
        b = tokens.shape[0]
        x = torch.cat([self.cls_token.expand(b, -1, -1), tokens], 1)
        pos = torch.cat([self.cls_pos.expand(b, -1, -1), self.pos_embed(centres)], 1)
        return self.norm(self.blocks(x, pos))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 6) cloud -> (B, num_groups + 1, trans_dim) tokens, the cls token first."""
        return self.encode_with_centres(points)[0]

    def encode_with_centres(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens as :meth:`forward` and the group centres (B, num_groups, 3), metres, cloud frame."""
        feats, centres, _ = self.group(points)
        tokens = self.encode_groups(self.reduce_dim(self.encoder(feats)), centres)
        return tokens, centres * self.config.xyz_scale_m


def prepare_points(cloud_xyzrgb: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Draw a fixed-size (num_points, 6) float32 subset of a back-projected cloud.

    Clouds with fewer points are padded by drawing repeats, so every observation has one shape.
    """
    cloud = np.asarray(cloud_xyzrgb, dtype=np.float32)
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise ValueError(f"expected an N x 6 cloud (xyz, rgb), got shape {cloud.shape}")
    if len(cloud) == 0:
        raise ValueError("the observation has no valid depth pixels: cannot encode an empty cloud")
    idx = rng.choice(len(cloud), num_points, replace=len(cloud) < num_points)
    return cloud[idx]


# -- checkpoints --------------------------------------------------------------------------------

def save_pointbert(encoder: PointBertEncoder, path: str | Path) -> None:
    """Save an encoder in this module's format (state dict with its config embedded)."""
    torch.save({"format": CHECKPOINT_FORMAT, "config": asdict(encoder.config),
                "state_dict": encoder.state_dict()}, path)


def map_official_keys(state_dict: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Official Point-BERT keys -> this module's keys; returns (mapped, ignored key names)."""
    mapped, ignored = {}, []
    for key, value in state_dict.items():
        k = key.removeprefix("module.")
        for prefix in _OFFICIAL_PREFIXES:
            if k.startswith(prefix):
                k = k[len(prefix):]
                break
        if k.split(".")[0] in _OFFICIAL_IGNORED or not isinstance(value, torch.Tensor):
            ignored.append(key)
        else:
            mapped[k] = value
    return mapped, ignored


def load_pointbert(encoder: PointBertEncoder, path: str | Path) -> dict:
    """Load encoder weights from a checkpoint of this module's format or an official Point-BERT one.

    The file is read with ``weights_only=True``: an official checkpoint whose training state holds
    pickled objects (an ``argparse.Namespace``, say) is refused rather than unpickled, since
    unpickling can run arbitrary code; the error says how to re-save a trusted one as plain data.

    Args:
        encoder: The encoder to fill in place.
        path: Checkpoint file.

    Returns:
        A report: ``{"format": "moflo" | "official", "ignored": [...], "adapted": [...]}``.

    Raises:
        FileNotFoundError: No file at ``path``.
        ovmm.safe_load.UnsafeCheckpointError: The file holds pickled objects beyond tensors and
            plain data (a ValueError naming the file and how to convert it).
        ValueError: The file's architecture differs from ``encoder``'s (the message lists the
            differing config fields, or the keys whose shapes differ and the sizes they imply).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no Point-BERT checkpoint at {path}")
    raw = load_weights_only(path)
    if isinstance(raw, dict) and raw.get("format") == CHECKPOINT_FORMAT:
        theirs = PointBertConfig(**raw["config"])
        mine, other = flatten(encoder.config), flatten(theirs)
        diff = {k: (other[k], mine[k]) for k in mine if k != "finetune" and mine[k] != other[k]}
        if diff:
            lines = ", ".join(f"{k}: {a} (checkpoint) vs {b} (encoder)" for k, (a, b) in diff.items())
            raise ValueError(f"Point-BERT checkpoint {path} has another architecture: {lines}")
        encoder.load_state_dict(raw["state_dict"])
        return {"format": "moflo", "ignored": [], "adapted": []}
    if isinstance(raw, dict):
        for key in ("base_model", "model", "state_dict"):
            if isinstance(raw.get(key), dict):
                raw = raw[key]
                break
    mapped, ignored = map_official_keys(raw)
    own = encoder.state_dict()
    adapted = []
    w_key = "encoder.first_conv.0.weight"
    if w_key in mapped and mapped[w_key].shape[1] == 3 and own[w_key].shape[1] == 6:
        mapped[w_key] = torch.cat([mapped[w_key], torch.zeros_like(mapped[w_key])], dim=1)
        adapted.append(f"{w_key}: rgb input channels zero-initialised")
    missing = sorted(set(own) - set(mapped))
    unexpected = sorted(set(mapped) - set(own))
    bad_shape = {k: (tuple(mapped[k].shape), tuple(own[k].shape)) for k in own
                 if k in mapped and mapped[k].shape != own[k].shape}
    if missing or unexpected or bad_shape:
        hint = _implied_sizes(mapped)
        raise ValueError(
            f"{path} does not match this Point-BERT encoder ({encoder.config}): "
            f"{len(missing)} missing keys {missing[:6]}, {len(unexpected)} unexpected keys {unexpected[:6]}, "
            f"shape mismatches (checkpoint vs encoder) {dict(list(bad_shape.items())[:6])}; "
            f"the checkpoint implies {hint}")
    encoder.load_state_dict(mapped)
    return {"format": "official", "ignored": ignored, "adapted": adapted}


def _implied_sizes(sd: dict[str, torch.Tensor]) -> dict[str, int]:
    """Encoder sizes read off a state dict's shapes, for error messages."""
    out = {}
    if "reduce_dim.weight" in sd:
        out["trans_dim"], out["encoder_dim"] = sd["reduce_dim.weight"].shape
    if "encoder.first_conv.0.weight" in sd:
        out["in_channels"] = sd["encoder.first_conv.0.weight"].shape[1]
    depth = {int(k.split(".")[2]) for k in sd if k.startswith("blocks.blocks.")}
    if depth:
        out["depth"] = max(depth) + 1
    return out


# -- masked point modelling -------------------------------------------------------------------

def chamfer_distance(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Symmetric squared-L2 Chamfer distance between (B, n, 3) and (B, m, 3) sets, averaged."""
    d = torch.cdist(pred, target) ** 2
    return d.min(-1).values.mean() + d.min(-2).values.mean()


class MaskedPointPretrainer(nn.Module):
    """Masked point modelling around a :class:`PointBertEncoder`.

    Each step hides ``mask_ratio`` of each cloud's groups from the encoder; a small decoder sees
    the encoded visible groups plus a mask token at every hidden centre and predicts the hidden
    groups' points (relative to their centres). The loss is their Chamfer distance.

    Args:
        encoder: The encoder to pretrain (trained in place).
        mask_ratio: Share of groups hidden per cloud.
        decoder_depth: Decoder transformer blocks.
    """

    def __init__(self, encoder: PointBertEncoder, mask_ratio: float = 0.6, decoder_depth: int = 2):
        super().__init__()
        c = encoder.config
        if not 0.0 < mask_ratio < 1.0:
            raise ValueError(f"mask_ratio must be in (0, 1), got {mask_ratio}")
        self.encoder = encoder
        self.mask_ratio = mask_ratio
        d = c.trans_dim
        self.mask_token = nn.Parameter(torch.zeros(1, 1, d))
        self.decoder_pos = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, d))
        self.decoder = TransformerEncoder(d, decoder_depth, c.num_heads)
        self.decoder_norm = nn.LayerNorm(d)
        self.predict = nn.Linear(d, 3 * c.group_size)

    def forward(self, points: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Chamfer reconstruction loss of the hidden groups of (B, N, 6) clouds."""
        enc = self.encoder
        feats, centres, rel = enc.group(points)
        b, g, k, _ = rel.shape
        n_mask = max(1, int(round(self.mask_ratio * g)))
        order = torch.rand(b, g, generator=generator, device=points.device).argsort(-1)
        hidden, visible = order[:, :n_mask], order[:, n_mask:]
        tokens = enc.reduce_dim(enc.encoder(feats))
        encoded = enc.encode_groups(_gather(tokens, visible), _gather(centres, visible))[:, 1:]
        x = torch.cat([encoded, self.mask_token.expand(b, n_mask, -1)], 1)
        pos = self.decoder_pos(torch.cat([_gather(centres, visible), _gather(centres, hidden)], 1))
        x = self.decoder_norm(self.decoder(x, pos))[:, -n_mask:]
        pred = self.predict(x).reshape(b * n_mask, k, 3)
        target = _gather(rel.reshape(b, g, k * 3), hidden).reshape(b * n_mask, k, 3)
        return chamfer_distance(pred, target)
