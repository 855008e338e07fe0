"""k-nearest-neighbour search and ball query on (B, N, 3) tensors; device follows the inputs.

:func:`knn_points` computes exact squared distances in query chunks (bounded memory) and keeps the
k smallest with ``torch.topk``. :func:`ball_query` is the PointNet++ grouping: up to k neighbours
within a radius, the missing slots padded with the nearest neighbour (which is always inside the
ball when the query is one of the points). The ``*_naive`` functions are loop references for the
equivalence tests.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from dsmnet_ros.errors import DsmnetError

#: query rows per chunk: CHUNK x N float32 distances stay around 64 MB for N = 16k
_CHUNK = 1024


class KnnError(DsmnetError):
    """Bad input to kNN / ball query."""


class KnnResult(NamedTuple):
    """dists_sq: (B, M, k) squared distances, ascending; idx: (B, M, k) int64 indices into points."""

    dists_sq: torch.Tensor
    idx: torch.Tensor


def _check(query: torch.Tensor, points: torch.Tensor, k: int) -> None:
    if query.dim() != 3 or points.dim() != 3 or query.shape[-1] != 3 or points.shape[-1] != 3:
        raise KnnError(f"knn: query {tuple(query.shape)} and points {tuple(points.shape)} must be (B, *, 3)")
    if query.shape[0] != points.shape[0]:
        raise KnnError(f"knn: batch sizes differ ({query.shape[0]} vs {points.shape[0]})")
    if not 1 <= k <= points.shape[1]:
        raise KnnError(f"knn: k={k} must be in [1, N={points.shape[1]}]")


def pairwise_sq_dists(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, M, 3), (B, N, 3) -> (B, M, N) squared distances (differentiable, clamped at 0)."""
    d = (a * a).sum(-1, keepdim=True) - 2.0 * a @ b.transpose(1, 2) + (b * b).sum(-1)[:, None, :]
    return d.clamp_min_(0.0) if not d.requires_grad else d.clamp_min(0.0)


def knn_points(query: torch.Tensor, points: torch.Tensor, k: int) -> KnnResult:
    """Exact kNN of every query point among ``points``.

    On CPU the indices come from a scipy k-d tree (O(M log N)); on other devices from chunked
    dense distances (:func:`knn_points_dense`). Either way the distances are recomputed from
    the gathered points, so they carry gradients to both inputs.

    Args:
        query: (B, M, 3).
        points: (B, N, 3).
        k: neighbours per query.
    Returns:
        KnnResult with (B, M, k) ascending squared distances and indices.
    """
    _check(query, points, k)
    if query.device.type != "cpu":
        return knn_points_dense(query, points, k)
    q_np = query.detach().to(torch.float64).numpy()
    p_np = points.detach().to(torch.float64).numpy()
    idx = np.empty((query.shape[0], query.shape[1], k), dtype=np.int64)
    for b in range(query.shape[0]):
        _, found = cKDTree(p_np[b]).query(q_np[b], k=k)
        idx[b] = found.reshape(query.shape[1], k)
    idx_t = torch.from_numpy(idx)
    dists = (gather_points(points, idx_t) - query[:, :, None, :]).pow(2).sum(-1)
    return KnnResult(dists, idx_t)


def knn_points_dense(query: torch.Tensor, points: torch.Tensor, k: int) -> KnnResult:
    """:func:`knn_points` by chunked dense distances + ``torch.topk`` (any device)."""
    _check(query, points, k)
    dists, idxs = [], []
    for start in range(0, query.shape[1], _CHUNK):
        d = pairwise_sq_dists(query[:, start:start + _CHUNK], points)
        dd, ii = torch.topk(d, k, dim=-1, largest=False, sorted=True)
        dists.append(dd)
        idxs.append(ii)
    return KnnResult(torch.cat(dists, 1), torch.cat(idxs, 1))


class NeighbourIndex:
    """A reusable nearest-neighbour index over one cloud (N, 3): a k-d tree on CPU, dense
    distances elsewhere. For loops that query the same target many times (ICP-style
    refinement), building it once saves the per-call tree construction."""

    def __init__(self, points: torch.Tensor) -> None:
        if points.dim() != 2 or points.shape[-1] != 3 or points.shape[0] < 1:
            raise KnnError(f"NeighbourIndex: points must be (N>=1, 3), got {tuple(points.shape)}")
        self.points = points
        self._tree = cKDTree(points.detach().to(torch.float64).numpy()) if points.device.type == "cpu" else None

    def query(self, query: torch.Tensor, k: int = 1) -> KnnResult:
        """query (M, 3) -> KnnResult with (M, k) squared distances and indices."""
        if self._tree is None:
            res = knn_points_dense(query[None], self.points[None], k)
            return KnnResult(res.dists_sq[0], res.idx[0])
        _, found = self._tree.query(query.detach().to(torch.float64).numpy(), k=k)
        idx = torch.from_numpy(np.asarray(found, dtype=np.int64).reshape(query.shape[0], k))
        dists = (self.points[idx] - query[:, None, :]).pow(2).sum(-1)
        return KnnResult(dists, idx)


def knn_naive(query: np.ndarray, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference kNN of one cloud: query (M, 3), points (N, 3) -> ((M, k) sq dists, (M, k) idx)."""
    query = np.asarray(query, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    out_d = np.empty((len(query), k))
    out_i = np.empty((len(query), k), dtype=np.int64)
    for m, q in enumerate(query):
        d = np.array([float(np.sum((p - q) ** 2)) for p in points])
        order = np.argsort(d, kind="stable")[:k]
        out_d[m], out_i[m] = d[order], order
    return out_d, out_i


def ball_query(query: torch.Tensor, points: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Up to k neighbours within ``radius`` (nearest first), padded with the nearest neighbour.

    Args:
        query: (B, M, 3).
        points: (B, N, 3).
        radius: ball radius (same unit as the points), > 0.
        k: slots per query.
    Returns:
        (B, M, k) int64 indices. Slots with no neighbour in the ball repeat the nearest point.
    """
    if not radius > 0:
        raise KnnError(f"ball_query: radius must be > 0, got {radius}")
    dists, idx = knn_points(query, points, k)
    inside = dists <= radius * radius
    return torch.where(inside, idx, idx[..., :1].expand_as(idx))


def ball_query_naive(query: np.ndarray, points: np.ndarray, radius: float, k: int) -> np.ndarray:
    """Reference ball query of one cloud (loops), same padding rule -> (M, k) int64."""
    d, i = knn_naive(query, points, k)
    out = i.copy()
    for m in range(len(query)):
        for j in range(k):
            if d[m, j] > radius * radius:
                out[m, j] = i[m, 0]
    return out


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Batched gather: values (B, N, C), idx (B, ...) int64 -> (B, ..., C)."""
    B = values.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(values, 1, flat[..., None].expand(-1, -1, values.shape[-1]))
    return out.reshape(*idx.shape, values.shape[-1])
