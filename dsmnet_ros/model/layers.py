"""Building blocks shared by PCR and PCS: point-wise MLPs, neighbourhood grouping encoders,
variational heads and a local (kNN) attention with relative position encoding.

Tensors are (B, N, C) channels-last throughout (Linear layers act on the last dimension).
"""
from __future__ import annotations

import torch
from torch import nn

from dsmnet_ros.geometry.knn import gather_points


def mlp(channels: list[int], *, last_activation: bool = True) -> nn.Sequential:
    """Point-wise MLP c0 -> c1 -> ... with LayerNorm + GELU between layers."""
    layers: list[nn.Module] = []
    for i in range(len(channels) - 1):
        layers.append(nn.Linear(channels[i], channels[i + 1]))
        if i < len(channels) - 2 or last_activation:
            layers.append(nn.LayerNorm(channels[i + 1]))
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class NeighbourhoodEncoder(nn.Module):
    """PointNet++ set-abstraction cell: encode each centre's k neighbours, max-pool.

    Input per neighbour: offset to the centre (3), its length (1) and optional extra per-point
    channels (e.g. a weighting map). Output (B, M, out_dim).
    """

    def __init__(self, out_dim: int, extra_channels: int = 0) -> None:
        super().__init__()
        self.net = mlp([4 + extra_channels, out_dim, out_dim])
        self.post = nn.Linear(out_dim, out_dim)

    def forward(self, centres: torch.Tensor, points: torch.Tensor, idx: torch.Tensor,
                extra: torch.Tensor | None = None) -> torch.Tensor:
        """centres (B, M, 3); points (B, N, 3); idx (B, M, k) into points; extra (B, N, E)."""
        nbrs = gather_points(points, idx) - centres[:, :, None, :]  # (B, M, k, 3)
        parts = [nbrs, nbrs.norm(dim=-1, keepdim=True)]
        if extra is not None:
            parts.append(gather_points(extra, idx))
        feats = self.net(torch.cat(parts, -1))
        return self.post(feats.max(dim=2).values)


class GaussianHead(nn.Module):
    """VAE head: features -> (mu, logvar), reparameterised sample in training, mu at eval."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.mu = nn.Linear(in_dim, out_dim)
        self.logvar = nn.Linear(in_dim, out_dim)

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu = self.mu(feats)
        logvar = self.logvar(feats).clamp(-8.0, 4.0)
        if self.training:
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        else:
            z = mu
        return z, mu, logvar


class LocalAttention(nn.Module):
    """Scalar self-attention of each point over its k nearest points, with a learned encoding of
    the relative position (so the weights follow the local geometry, not absolute coordinates)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.pos = mlp([3, dim, dim], last_activation=False)
        self.out = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.scale = dim ** -0.5

    def forward(self, feats: torch.Tensor, xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C), xyz (B, N, 3), idx (B, N, k) -> (B, N, C) (residual added)."""
        q = self.q(feats)[:, :, None, :]
        pe = self.pos(gather_points(xyz, idx) - xyz[:, :, None, :])
        k = gather_points(self.k(feats), idx) + pe
        v = gather_points(self.v(feats), idx) + pe
        attn = torch.softmax((q * k).sum(-1) * self.scale, dim=-1)  # (B, N, k)
        return self.norm(feats + self.out((attn[..., None] * v).sum(2)))
