"""Geometry-aware point cloud sampling (PCS), paper Sec. 3.2.

Input: a noisy, unevenly dense union P (B, N, 3) in normalised units plus per-point weights
(B, N) from the R and D maps (ones in the first cycle iteration).

1. Density pre-selection: S seeds by weighted FPS (low-weight points are picked last).
2. Multi-resolution seed features: one PointNet++ cell per resolution k over the seed's k
   nearest input points (offsets, distance, weight).
3. Geometry-consistent self-attention: per resolution, each seed attends to its nearest seeds
   with a relative-position encoding; resolutions are then fused and attended once more.
4. Point-wise position regression O = seed + delta, |delta| bounded by ``max_offset`` per axis.

The significance map S(p_i) = min_j |p_i - o_j|^2 and the Chamfer loss (Eq. 3) live in
:mod:`dsmnet_ros.model.maps` and :mod:`dsmnet_ros.model.losses`.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from dsmnet_ros.geometry.fps import farthest_point_sample
from dsmnet_ros.geometry.knn import gather_points, knn_points
from dsmnet_ros.model.config import PCSConfig
from dsmnet_ros.model.layers import LocalAttention, NeighbourhoodEncoder, mlp


class Sampling(NamedTuple):
    """points: (B, S, 3) output O. seeds: (B, S, 3). seed_idx: (B, S) int64 into the input.
    confidence: (B, S) in [0, 1] (mean input weight around the seed, damped by the offset)."""

    points: torch.Tensor
    seeds: torch.Tensor
    seed_idx: torch.Tensor
    confidence: torch.Tensor


class PCSNet(nn.Module):
    def __init__(self, config: PCSConfig) -> None:
        super().__init__()
        self.config = config
        D = config.feat_dim
        self.encoders = nn.ModuleList(NeighbourhoodEncoder(D, extra_channels=1) for _ in config.resolutions)
        self.attention = nn.ModuleList(LocalAttention(D) for _ in config.resolutions)
        self.fuse = mlp([D * len(config.resolutions), 2 * D, D])
        self.final_attention = LocalAttention(D)
        self.head = mlp([D, D, 3], last_activation=False)

    def forward(self, points: torch.Tensor, weights: torch.Tensor | None = None,
                n_output: int | None = None, seed_idx: torch.Tensor | None = None) -> Sampling:
        """points (B, N, 3) normalised; weights (B, N) in [0, 1]; n_output S <= N."""
        cfg = self.config
        B, N, _ = points.shape
        S = min(int(n_output or cfg.n_output), N)
        if weights is None:
            weights = torch.ones(B, N, dtype=points.dtype, device=points.device)
        if seed_idx is None:
            uniform = bool(torch.all(weights == weights[:, :1]))
            seed_idx = farthest_point_sample(points, S, weights=None if uniform else weights + 1e-3)
        seeds = gather_points(points, seed_idx)
        k_max = min(max(cfg.resolutions), N)
        nbr_idx = knn_points(seeds, points, k_max).idx
        extra = weights[..., None]
        seed_nbrs = knn_points(seeds, seeds, min(cfg.attention_k, S)).idx
        per_resolution = []
        for k, enc, attn in zip(cfg.resolutions, self.encoders, self.attention):
            f = enc(seeds, points, nbr_idx[..., :min(k, k_max)], extra)
            per_resolution.append(attn(f, seeds, seed_nbrs))
        fused = self.final_attention(self.fuse(torch.cat(per_resolution, -1)), seeds, seed_nbrs)
        delta = torch.tanh(self.head(fused)) * cfg.max_offset
        out = seeds + delta
        support = gather_points(extra, nbr_idx[..., :min(cfg.resolutions[0], k_max)]).mean(2)[..., 0]
        confidence = support.clamp(0, 1) * torch.exp(-delta.norm(dim=-1) / cfg.max_offset)
        return Sampling(out, seeds, seed_idx, confidence)
