"""The bc-transformer network: a causal transformer over observation frames with a GMM action head.

Following robomimic's BC-Transformer-GMM: each frame of the context (normalised low-dimensional
observations) is embedded, the projected instruction embedding and a learned position embedding
are added to every frame, a causal transformer mixes the frames, and a GMM head gives, at every
position, a mixture over the normalised 7-dim arm+gripper action.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from manip.bc.config import LANG_DIM, POLICY_ACTION_DIM, BCConfig


class GMMHead(nn.Module):
    """Mixture-of-Gaussians head (diagonal components), robomimic-style.

    Args:
        in_dim: feature width.
        action_dim: action width.
        modes: mixture components.
        min_std: floor on each component's std.
    """

    def __init__(self, in_dim: int, action_dim: int, modes: int, min_std: float):
        super().__init__()
        self.action_dim, self.modes, self.min_std = action_dim, modes, min_std
        self.mean = nn.Linear(in_dim, modes * action_dim)
        self.scale = nn.Linear(in_dim, modes * action_dim)
        self.logits = nn.Linear(in_dim, modes)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Component means and stds ``(..., modes, action_dim)`` and mixture logits ``(..., modes)``."""
        shape = (*h.shape[:-1], self.modes, self.action_dim)
        std = nn.functional.softplus(self.scale(h)).view(shape) + self.min_std
        return self.mean(h).view(shape), std, self.logits(h)

    @staticmethod
    def distribution(mean: torch.Tensor, std: torch.Tensor, logits: torch.Tensor) -> MixtureSameFamily:
        """The mixture as a torch distribution over ``(..., action_dim)``."""
        return MixtureSameFamily(Categorical(logits=logits), Independent(Normal(mean, std), 1))


class BCTransformer(nn.Module):
    """Causal transformer policy over ``(B, T, obs_dim)`` frames and a ``(B, 384)`` instruction embedding.

    Args:
        cfg: model configuration.
    """

    def __init__(self, cfg: BCConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        self.obs_embed = nn.Linear(cfg.obs_dim, d)
        self.lang_embed = nn.Linear(LANG_DIM, d)
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.context_frames, d))
        nn.init.normal_(self.pos_embed, std=0.02)
        self.drop = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(d, cfg.num_heads, 4 * d, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.num_layers, norm=nn.LayerNorm(d),
                                                 enable_nested_tensor=False)
        self.head = GMMHead(d, POLICY_ACTION_DIM, cfg.gmm_modes, cfg.gmm_min_std)
        mask = torch.triu(torch.full((cfg.context_frames, cfg.context_frames), float("-inf")), diagonal=1)
        self.register_buffer("causal_mask", mask, persistent=False)

    def forward(self, obs: torch.Tensor, lang: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """GMM parameters at every position: means/stds ``(B, T, modes, 7)``, logits ``(B, T, modes)``."""
        T = obs.shape[1]
        if T > self.cfg.context_frames:
            raise ValueError(f"context of {T} frames is longer than the model's {self.cfg.context_frames}")
        x = self.obs_embed(obs) + self.lang_embed(lang)[:, None] + self.pos_embed[:, :T]
        h = self.transformer(self.drop(x), mask=self.causal_mask[:T, :T], is_causal=True)
        return self.head(h)

    def log_prob(self, obs: torch.Tensor, lang: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Log-likelihood ``(B, T)`` of normalised actions ``(B, T, 7)`` at every position."""
        return GMMHead.distribution(*self(obs, lang)).log_prob(actions)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, lang: torch.Tensor, temperature: float = 0.0,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """Normalised action ``(B, 7)`` for the last frame of each context.

        ``temperature == 0`` takes the mean of the most likely component (deterministic, the stable
        choice at evaluation); otherwise a component is drawn from the logits divided by the
        temperature and its Gaussian sampled with stds scaled by it.
        """
        mean, std, logits = (x[:, -1] for x in self(obs, lang))
        if temperature <= 0:
            k = logits.argmax(-1)
            return mean[torch.arange(len(k)), k]
        k = torch.multinomial(torch.softmax(logits / temperature, -1), 1, generator=generator)[:, 0]
        rows = torch.arange(len(k))
        noise = torch.randn(mean[rows, k].shape, generator=generator)
        return mean[rows, k] + temperature * std[rows, k] * noise
