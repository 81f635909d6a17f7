"""Frozen configurations of the MoFlo pose model and its baselines, with named presets.

``paper`` is the configuration of the MoFlo paper (appendix B): Point-BERT with 64 groups plus a
global token (65 tokens of width 256), the CLIP ViT-B/16 text tower (per-token width 512, 77
tokens), and an 8-block cross-attention head of width 384 with 8 heads, FFN x4 and dropout 0.1.
``cpu_small`` is the default for CPU work: the same token counts (65 visual tokens) over a
2048-point cloud, a 4-block Point-BERT of width 128, the shipped MiniLM text encoder (width 384,
24 tokens) and a 4-block head of width 128 with 4 heads, with the group centres' positions added
to the visual tokens (``head.visual_positions``) and half the training flow times at 0
(``head.flow_time_zero_share``).

Every configuration names its head ``kind``; the baselines share everything but the head.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace

#: Head kinds: MoFlo's x1-prediction flow and the ablation / baseline heads of the paper.
#: Head kinds, named as the placer each one serves.
HEAD_KINDS = ("moflo", "velocity_flow", "regression", "n2m", "score_only")
#: Earlier names of the head kinds, as checkpoints and cards written before store them.
LEGACY_HEAD_KINDS = {"x1_flow": "moflo", "gmm": "n2m", "scorer": "score_only"}


@dataclass(frozen=True)
class PointBertConfig:
    """Point-BERT visual encoder over the back-projected ego cloud (xyz in the base frame, rgb).

    Attributes:
        num_points: Points drawn from the cloud per observation (random subset, or repeats).
        num_groups: Farthest-point-sampled group centres; the encoder emits ``num_groups + 1``
            tokens (the extra one is the global/cls token).
        group_size: Nearest neighbours per group.
        in_channels: 3 (xyz relative to the group centre) or 6 (plus rgb in [0, 1]).
        encoder_dim: Output width of the per-group mini-PointNet.
        trans_dim: Width of the transformer and of the emitted tokens.
        depth: Transformer blocks.
        num_heads: Attention heads.
        xyz_scale_m: Base-frame coordinates are divided by this so a kitchen view spans about
            [-1, 1] (Point-BERT was designed for unit-scale clouds).
        finetune: Train the encoder end to end with the head; when False it is frozen and its
            tokens may be cached per observation.
    """

    num_points: int = 8192
    num_groups: int = 64
    group_size: int = 32
    in_channels: int = 6
    encoder_dim: int = 256
    trans_dim: int = 256
    depth: int = 12
    num_heads: int = 8
    xyz_scale_m: float = 3.0
    finetune: bool = False


@dataclass(frozen=True)
class TextConfig:
    """Frozen text encoder whose per-token last hidden states condition the head.

    Attributes:
        encoder: ``"minilm"`` (the shipped all-MiniLM-L6-v2, offline) or ``"clip"`` (open_clip,
            weights from a user file given by the ``clip_weights_path`` setting).
        clip_model_name: open_clip architecture name when ``encoder == "clip"``.
        dim: Per-token hidden width (384 for MiniLM, 512 for CLIP ViT-B/16's text tower).
        max_tokens: Tokens kept per instruction (padding is masked out).
    """

    encoder: str = "clip"
    clip_model_name: str = "ViT-B-16"
    dim: int = 512
    max_tokens: int = 77


@dataclass(frozen=True)
class HeadConfig:
    """Cross-attention pose head (the backbone shared by every head kind) and its training rule.

    Attributes:
        kind: One of :data:`HEAD_KINDS`.
        d_model: Width of the query token and the projected context tokens.
        depth: Cross-attention blocks.
        num_heads: Attention heads.
        ffn_mult: FFN hidden width as a multiple of ``d_model``.
        dropout: Dropout in attention and FFN.
        use_language: Attend to the language tokens too (False for the instruction-agnostic
            N2M baseline).
        gmm_components: Mixture components of the ``n2m`` head (a Gaussian mixture).
        gmm_min_std: Floor on the ``n2m`` head's per-axis standard deviation (encoded units, so
            ``pose_scale_m`` metres for position).
        flow_time_beta: (a, b) of the Beta distribution flow times are drawn from.
        flow_time_zero_share: Share of training flow times set to exactly 0 (the rest from the
            Beta). Why: with the source a Dirac at the origin of the robot-centric frame, ``x_t``
            at ``t > 0`` reveals ``x1 = (x_t - (1 - t) x0) / t``, so only times near 0 teach the
            head to read the target off the observation, and that is the time 1-step inference
            uses. 0 is the paper's rule.
        source_noise_m: Standard deviation (metres, per axis) of a Gaussian offset added to the
            flow source during training only (the flow heads). Why: with the source always at the
            origin, ``x_t / t`` gives ``x1`` away and the head learns that shortcut instead of
            reading the observation, so 1- and 10-step Euler drift apart; with a noisy source the
            shortcut is wrong by ``(1 - t) / t`` times the noise, the best prediction reads ``x1``
            off the observation at every ``t``, and inference (source exactly at the current pose,
            inside the training support) integrates a straight path. 0 is the paper's Dirac source.
        source_noise_rad: The same for the heading (radians).
        min_one_minus_t: Clip of ``1 - t`` in the x1-to-velocity conversion.
        euler_steps: Default Euler steps at inference for the flow heads.
        pose_scale_m: Metres per encoded position unit. Every pose is encoded relative to the
            capture pose ``x0`` (the frame the cloud is in, :mod:`moflo.pose`), so this fixed
            scale replaces any per-kitchen normalisation; 1 m keeps the offsets the placer sees
            (up to about 2 m) within a few units.
        visual_positions: Add a Fourier embedding of each Point-BERT group's centre (metres, in
            the capture frame, divided by ``pose_scale_m``) to its token in the head's context, so
            the head reads where things are in the same frame as the pose it predicts (a project
            addition, not in the paper; off in ``paper``).
        position_frequencies: Octaves of that embedding (wavelengths 8 m down to 8 m / 2^(n-1)).
        time_embedding_scale: Flow times are multiplied by this before their sinusoidal
            embedding (AdaLN's input). 1000 is DiT's convention for integer diffusion steps (the
            paper does not say); there the fastest feature turns a full radian between t = 0 and
            t = 0.001, so the head's output is rough in t near 0, where 1-step inference queries
            it. At 1 every feature turns at most a radian over the whole flow (the measured drift
            at 1000: ``docs/experiments.md``).
    """

    kind: str = "moflo"
    d_model: int = 384
    depth: int = 8
    num_heads: int = 8
    ffn_mult: int = 4
    dropout: float = 0.1
    use_language: bool = True
    gmm_components: int = 5
    gmm_min_std: float = 2e-3
    flow_time_beta: tuple[float, float] = (1.0, 4.0)
    flow_time_zero_share: float = 0.0
    source_noise_m: float = 0.0
    source_noise_rad: float = 0.0
    min_one_minus_t: float = 1e-3
    euler_steps: int = 1
    pose_scale_m: float = 1.0
    visual_positions: bool = False
    position_frequencies: int = 6
    time_embedding_scale: float = 1000.0

    def __post_init__(self):
        """Read an earlier kind name as today's; reject unknown kinds and widths the heads cannot split."""
        object.__setattr__(self, "kind", LEGACY_HEAD_KINDS.get(self.kind, self.kind))
        if self.kind not in HEAD_KINDS:
            raise ValueError(f"unknown head kind {self.kind!r}; valid kinds: {list(HEAD_KINDS)}")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by num_heads {self.num_heads}")

    @property
    def time_conditioned(self) -> bool:
        """Whether blocks take AdaLN scale/shift from the flow time (the flow heads only)."""
        return self.kind in ("moflo", "velocity_flow")


@dataclass(frozen=True)
class MoFloConfig:
    """A whole pose model: visual encoder, text encoder, head."""

    name: str = "paper"
    visual: PointBertConfig = field(default_factory=PointBertConfig)
    text: TextConfig = field(default_factory=TextConfig)
    head: HeadConfig = field(default_factory=HeadConfig)

    def with_head(self, kind: str, **head_changes) -> MoFloConfig:
        """The same encoders and backbone with another head kind (the paper's ablation rule)."""
        return replace(self, head=replace(self.head, kind=kind, **head_changes))

    def to_dict(self) -> dict:
        """Plain nested dict (what a checkpoint embeds)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MoFloConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        head = dict(d["head"])
        head["flow_time_beta"] = tuple(head["flow_time_beta"])
        return cls(name=d["name"], visual=_build(PointBertConfig, d["visual"]),
                   text=_build(TextConfig, d["text"]), head=_build(HeadConfig, head))


def _build(cls, d: dict):
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}; known: {sorted(known)}")
    return cls(**d)


def flatten(config) -> dict[str, object]:
    """Dotted field name -> value for a (nested) config dataclass."""
    out: dict[str, object] = {}
    for f in fields(config):
        value = getattr(config, f.name)
        if is_dataclass(value):
            out.update({f"{f.name}.{k}": v for k, v in flatten(value).items()})
        else:
            out[f.name] = value
    return out


def config_diff(a: MoFloConfig, b: MoFloConfig) -> dict[str, tuple[object, object]]:
    """Fields (dotted) whose values differ, as (value in ``a``, value in ``b``); ``name`` ignored."""
    fa, fb = flatten(a), flatten(b)
    return {k: (fa[k], fb[k]) for k in fa if k != "name" and fa[k] != fb[k]}


PAPER = MoFloConfig()

CPU_SMALL = MoFloConfig(
    name="cpu_small",
    visual=PointBertConfig(num_points=2048, num_groups=64, group_size=32, encoder_dim=128,
                           trans_dim=128, depth=4, num_heads=4),
    text=TextConfig(encoder="minilm", dim=384, max_tokens=24),
    head=HeadConfig(d_model=128, depth=4, num_heads=4, visual_positions=True, flow_time_zero_share=0.5,
                    source_noise_m=1.0, source_noise_rad=0.6, time_embedding_scale=1.0),
)

CONFIGS: dict[str, MoFloConfig] = {"paper": PAPER, "cpu_small": CPU_SMALL}


def get_config(name: str, head_kind: str | None = None) -> MoFloConfig:
    """A named preset, optionally with another head kind; an unknown name lists the known ones."""
    if name not in CONFIGS:
        raise ValueError(f"unknown MoFlo config {name!r}; known configs: {sorted(CONFIGS)}")
    config = CONFIGS[name]
    return config if head_kind is None else config.with_head(head_kind)
