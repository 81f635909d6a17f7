"""Gaussian-mixture log-likelihood and sampling sanity."""

import torch
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal

from moflo.gmm import gmm_log_prob, gmm_sample, tril_from_raw


def _params():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 3, generator=g)
    means = torch.randn(2, 3, 4, generator=g)
    L = tril_from_raw(torch.randn(2, 3, 10, generator=g), 4, 1e-3)
    return logits, means, L


def test_log_prob_matches_torch():
    logits, means, L = _params()
    ref = MixtureSameFamily(Categorical(logits=logits), MultivariateNormal(means, scale_tril=L))
    x = torch.randn(2, 5, 4)
    torch.testing.assert_close(gmm_log_prob(x, logits, means, L), ref.log_prob(x.transpose(0, 1)).T)
    torch.testing.assert_close(gmm_log_prob(x[:, 0], logits, means, L), ref.log_prob(x[:, 0]))


def test_sampling_moments_and_reproducibility():
    means = torch.tensor([[[0.5, -0.2, 0.1, 0.3]]])
    L = torch.diag_embed(torch.tensor([[[0.1, 0.2, 0.05, 0.3]]]))
    logits = torch.zeros(1, 1)
    s = gmm_sample(20_000, logits, means, L, torch.Generator().manual_seed(0))
    assert s.shape == (1, 20_000, 4)
    torch.testing.assert_close(s[0].mean(0), means[0, 0], atol=0.01, rtol=0)
    torch.testing.assert_close(s[0].std(0), torch.tensor([0.1, 0.2, 0.05, 0.3]), atol=0.01, rtol=0)
    a = gmm_sample(5, *_params(), generator=torch.Generator().manual_seed(3))
    b = gmm_sample(5, *_params(), generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)


def test_samples_near_a_mode_are_likelier():
    logits, means, L = _params()
    near = means[:, :1] + 0.01
    far = means[:, :1] + 10.0
    assert (gmm_log_prob(near, logits, means, L) > gmm_log_prob(far, logits, means, L)).all()
