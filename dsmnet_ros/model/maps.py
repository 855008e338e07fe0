"""The point-wise weighting maps of the cycle (paper Sec. 3.3).

* R (PCR significance) is computed by :meth:`PCRNet.significance` (top-5 row sums of M).
* S (PCS significance), Eq. after (2): S(p_i) = min_j |p_i - o_j|^2.
* D (distribution map), Eq. 4: draw M samples a_j from each point's local Gaussian and sum their
  log-likelihoods under the global Gaussian.

The ``*_weights`` helpers turn raw maps into weights in [0, 1] for the other module.
"""
from __future__ import annotations

import math

import torch

from dsmnet_ros.geometry.knn import knn_points


def significance_s(points: torch.Tensor, sampled: torch.Tensor) -> torch.Tensor:
    """S map: points (B, N, 3), sampled O (B, S, 3) -> (B, N) squared distance to the nearest o."""
    return knn_points(points, sampled, 1).dists_sq[..., 0]


def distribution_d(local_mu: torch.Tensor, local_logvar: torch.Tensor, global_mu: torch.Tensor,
                   global_logvar: torch.Tensor, n_samples: int = 4,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """D map (Eq. 4), averaged over feature channels.

    Args:
        local_mu, local_logvar: (B, N, C) per-point local Gaussian.
        global_mu, global_logvar: (B, C) the cloud's global Gaussian.
        n_samples: M samples per point.
    Returns:
        (B, N) sum over the M samples of the mean (over channels) global log-likelihood.
    """
    std_l = torch.exp(0.5 * local_logvar)
    gen_device = generator.device if generator is not None else local_mu.device
    eps = torch.randn((n_samples, *local_mu.shape), dtype=local_mu.dtype, device=gen_device,
                      generator=generator).to(local_mu.device)
    samples = local_mu[None] + eps * std_l[None]  # (M, B, N, C)
    mu_g = global_mu[None, :, None, :]
    logvar_g = global_logvar[None, :, None, :]
    log_sigma = 0.5 * logvar_g
    loglik = -(samples - mu_g) ** 2 / (2 * torch.exp(logvar_g)) - log_sigma - 0.5 * math.log(2 * math.pi)
    return loglik.mean(-1).sum(0)


def s_weights(s_map: torch.Tensor) -> torch.Tensor:
    """(B, N) S map -> weights in (0, 1]: 1 / (1 + S / median(S)) (geometric outliers -> 0)."""
    med = s_map.median(dim=1, keepdim=True).values.clamp_min(1e-12)
    return 1.0 / (1.0 + s_map / med)


def d_weights(d_map: torch.Tensor) -> torch.Tensor:
    """(B, N) D map -> weights in (0, 1): a logistic of the robust z-score (typical points ~0.5+,
    points whose neighbourhood is unlikely under the global distribution -> 0)."""
    med = d_map.median(dim=1, keepdim=True).values
    mad = (d_map - med).abs().median(dim=1, keepdim=True).values.clamp_min(1e-6)
    return torch.sigmoid(1.0 + (d_map - med) / (1.4826 * mad))


def r_weights(r_map: torch.Tensor) -> torch.Tensor:
    """(B, N) R map -> weights in [0, 1] (divided by the per-cloud maximum)."""
    return r_map / r_map.amax(1, keepdim=True).clamp_min(1e-12)
