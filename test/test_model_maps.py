"""The weighting maps R, S, D and the losses against hand computations."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dsmnet_ros.model.config import tiny_config
from dsmnet_ros.model.losses import registration_loss, sampling_loss
from dsmnet_ros.model.maps import d_weights, distribution_d, s_weights, significance_s
from dsmnet_ros.model.pcr import PCRNet, kl_divergence

torch.set_num_threads(1)


def test_significance_r_is_top5_row_sum():
    net = PCRNet(tiny_config().pcr)
    sim = torch.softmax(torch.randn(2, 30, 40, generator=torch.Generator().manual_seed(0)), dim=-1)
    r_source, r_target = net.significance(sim)
    expected = np.sort(sim.numpy(), axis=-1)[..., -5:].sum(-1)
    np.testing.assert_allclose(r_source.numpy(), expected, rtol=1e-6)
    assert r_target.shape == (2, 40)
    assert float(r_source.max()) <= 1.0 + 1e-6 and float(r_target.max()) <= 1.0 + 1e-6


def test_significance_s_is_min_squared_distance():
    rng = np.random.default_rng(0)
    p, o = rng.normal(size=(50, 3)), rng.normal(size=(20, 3))
    expected = ((p[:, None] - o[None]) ** 2).sum(-1).min(1)
    got = significance_s(torch.from_numpy(p)[None], torch.from_numpy(o)[None])[0].numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    w = s_weights(torch.from_numpy(expected)[None])[0].numpy()
    assert np.all((w > 0) & (w <= 1)) and w[np.argmax(expected)] == w.min()


def test_distribution_d_matches_eq4():
    gen = torch.Generator().manual_seed(3)
    mu_l, logvar_l = torch.randn(1, 6, 4, generator=gen), torch.randn(1, 6, 4, generator=gen) * 0.3
    mu_g, logvar_g = torch.randn(1, 4, generator=gen), torch.randn(1, 4, generator=gen) * 0.3
    got = distribution_d(mu_l, logvar_l, mu_g, logvar_g, n_samples=3, generator=torch.Generator().manual_seed(7))
    eps = torch.randn((3, 1, 6, 4), generator=torch.Generator().manual_seed(7))
    a = mu_l[None] + eps * torch.exp(0.5 * logvar_l)[None]
    sigma = torch.exp(0.5 * logvar_g)
    ll = -(a - mu_g[None, :, None]) ** 2 / (2 * sigma[None, :, None] ** 2) - torch.log(sigma)[None, :, None] \
        - math.log(math.sqrt(2 * math.pi))
    torch.testing.assert_close(got, ll.mean(-1).sum(0))
    w = d_weights(got)
    assert float(w.min()) > 0 and float(w.max()) < 1


def test_kl_is_zero_at_prior_and_positive_elsewhere():
    assert float(kl_divergence(torch.zeros(5), torch.zeros(5))) == pytest.approx(0.0)
    assert float(kl_divergence(torch.ones(5), torch.zeros(5))) == pytest.approx(0.5)


def test_registration_and_sampling_losses():
    pts = torch.randn(2, 10, 3, dtype=torch.float64)
    eye = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    shifted = eye.clone()
    shifted[:, 0, 3] = 0.3
    assert float(registration_loss(pts, eye, eye)) == pytest.approx(0.0)
    assert float(registration_loss(pts, shifted, eye)) == pytest.approx(0.3)
    assert float(sampling_loss(pts, pts)) == pytest.approx(0.0, abs=1e-12)
    assert float(sampling_loss(pts + torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64), pts)) > 0


def test_sampling_loss_ignores_unobserved_target_surface():
    rng = np.random.default_rng(4)
    observed = torch.from_numpy(rng.uniform(0, 1, (1, 200, 3)) * [1, 1, 0])  # the z=0 face was seen
    hidden = torch.from_numpy(rng.uniform(0, 1, (1, 100, 3)) * [1, 1, 0] + [0, 0, 2.0])  # a face never seen
    target = torch.cat([observed, hidden], 1)
    full = float(sampling_loss(observed, target))
    masked = float(sampling_loss(observed, target, observed=observed, observable_distance=0.25))
    assert masked == pytest.approx(0.0, abs=1e-9)
    assert full > 1.0  # the hidden face dominates the plain Eq. 3 value
