"""Chamfer distance (paper Eq. 3: mean squared nearest-neighbour distance, both ways).

:func:`chamfer_distance` is batched, chunked, differentiable and runs on the inputs' device;
:func:`chamfer_naive` is the loop reference of the equivalence test.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from dsmnet_ros.geometry.knn import KnnError, knn_points


class ChamferResult(NamedTuple):
    """cd: (B,) CD-L2 = mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2.
    a_to_b_sq: (B, N) per-point squared NN distance of a in b (this is S(p) when a=P, b=O).
    b_to_a_sq: (B, M). idx_a_to_b: (B, N) int64. idx_b_to_a: (B, M) int64."""

    cd: torch.Tensor
    a_to_b_sq: torch.Tensor
    b_to_a_sq: torch.Tensor
    idx_a_to_b: torch.Tensor
    idx_b_to_a: torch.Tensor


def chamfer_distance(a: torch.Tensor, b: torch.Tensor, *, weights_a: torch.Tensor | None = None
                     ) -> ChamferResult:
    """Symmetric squared Chamfer distance between a (B, N, 3) and b (B, M, 3).

    ``weights_a`` (B, N), optional, turns the a->b mean into a weighted mean (weights sum
    normalised per batch element); the b->a term is unweighted.
    """
    if a.dim() != 3 or b.dim() != 3:
        raise KnnError(f"chamfer: inputs must be (B, *, 3), got {tuple(a.shape)}, {tuple(b.shape)}")
    ab = knn_points(a, b, 1)
    ba = knn_points(b, a, 1)
    d_ab, d_ba = ab.dists_sq[..., 0], ba.dists_sq[..., 0]
    if weights_a is None:
        term_a = d_ab.mean(1)
    else:
        term_a = (d_ab * weights_a).sum(1) / weights_a.sum(1).clamp_min(1e-12)
    return ChamferResult(term_a + d_ba.mean(1), d_ab, d_ba, ab.idx[..., 0], ba.idx[..., 0])


def chamfer_naive(a: np.ndarray, b: np.ndarray) -> float:
    """Reference CD-L2 of two clouds a (N, 3), b (M, 3), float64 loops."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)

    def one_way(x: np.ndarray, y: np.ndarray) -> float:
        total = 0.0
        for p in x:
            total += min(float(np.sum((p - q) ** 2)) for q in y)
        return total / len(x)

    return one_way(a, b) + one_way(b, a)
