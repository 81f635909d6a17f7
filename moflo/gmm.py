"""Full-covariance Gaussian mixtures over encoded poses: the N2M-style head's density.

Parameters come batched: ``logits`` (B, K), ``means`` (B, K, D), ``scale_tril`` (B, K, D, D)
lower-triangular with a positive diagonal (the Cholesky factor of each covariance).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def tril_from_raw(raw: torch.Tensor, dim: int, min_std: float) -> torch.Tensor:
    """(..., D(D+1)/2) unconstrained numbers -> (..., D, D) Cholesky factors, diagonal >= min_std."""
    rows, cols = torch.tril_indices(dim, dim, device=raw.device)
    L = raw.new_zeros(*raw.shape[:-1], dim, dim)
    L[..., rows, cols] = raw
    diag = F.softplus(torch.diagonal(L, dim1=-2, dim2=-1)) + min_std
    return L.tril(-1) + torch.diag_embed(diag)


def gmm_log_prob(x: torch.Tensor, logits: torch.Tensor, means: torch.Tensor,
                 scale_tril: torch.Tensor) -> torch.Tensor:
    """Log-density of points under each batch row's mixture.

    Args:
        x: (B, N, D) points (N evaluated per mixture) or (B, D) one point per mixture.
        logits: (B, K) mixture logits.
        means: (B, K, D).
        scale_tril: (B, K, D, D).

    Returns:
        (B, N) or (B,) log-densities.
    """
    single = x.dim() == 2
    if single:
        x = x[:, None]
    d = x.shape[-1]
    diff = x[:, :, None, :] - means[:, None]  # (B, N, K, D)
    L = scale_tril[:, None].expand(-1, diff.shape[1], -1, -1, -1)
    z = torch.linalg.solve_triangular(L, diff[..., None], upper=False)[..., 0]
    log_det = torch.log(torch.diagonal(scale_tril, dim1=-2, dim2=-1)).sum(-1)  # (B, K)
    comp = -0.5 * (z ** 2).sum(-1) - log_det[:, None] - 0.5 * d * math.log(2 * math.pi)
    out = torch.logsumexp(F.log_softmax(logits, -1)[:, None] + comp, dim=-1)
    return out[:, 0] if single else out


def gmm_sample(n: int, logits: torch.Tensor, means: torch.Tensor, scale_tril: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
    """``n`` samples per batch row: (B, n, D). An explicit generator makes it reproducible."""
    b, _, d = means.shape
    comp = torch.multinomial(F.softmax(logits, -1), n, replacement=True, generator=generator)
    mu = torch.gather(means, 1, comp[..., None].expand(-1, -1, d))
    L = torch.gather(scale_tril, 1, comp[..., None, None].expand(-1, -1, d, d))
    eps = torch.randn(b, n, d, 1, generator=generator, dtype=means.dtype, device=means.device)
    return mu + (L @ eps)[..., 0]
