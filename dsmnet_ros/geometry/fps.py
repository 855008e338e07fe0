"""Farthest point sampling (FPS), optionally weighted.

Three implementations of the same rule (start at ``start_index``, then repeatedly take the point
whose distance to the chosen set, times its weight, is largest):

* :func:`farthest_point_sample` - the entry point. Unweighted CPU inputs use the compiled
  ``fpsample`` library (vanilla FPS below ``BUCKET_MIN_POINTS`` points; above, its bucket/k-d
  line variant, 3-12x faster, which follows the same rule but may order near-ties
  differently); everything else (weights, CUDA tensors, batches) uses the vectorised torch
  loop :func:`fps_torch`, which runs on the inputs' device.
* :func:`fps_naive` - a plain numpy reference used by the equivalence tests.

Indices are int64. Ties are broken towards the lowest index in the torch and naive versions.
"""
from __future__ import annotations

import numpy as np
import torch

from dsmnet_ros.errors import DsmnetError

try:  # compiled FPS; optional
    import fpsample as _fpsample
except ImportError:  # pragma: no cover - fpsample is a listed requirement
    _fpsample = None


#: clouds at least this large use fpsample's bucket FPS (measured: 10240 -> 4096 in 31 ms vs 374 ms)
BUCKET_MIN_POINTS = 4096


class SamplingError(DsmnetError):
    """Bad input to a sampling op (shape, count)."""


def _check(points: torch.Tensor, n_samples: int) -> None:
    if points.dim() != 3 or points.shape[-1] != 3:
        raise SamplingError(f"fps: points must be (B, N, 3), got {tuple(points.shape)}")
    if not 1 <= n_samples <= points.shape[1]:
        raise SamplingError(f"fps: n_samples={n_samples} must be in [1, N={points.shape[1]}]")


def fps_torch(points: torch.Tensor, n_samples: int, *, weights: torch.Tensor | None = None,
              start_index: int = 0) -> torch.Tensor:
    """Batched (weighted) FPS on the points' device.

    Args:
        points: (B, N, 3) float.
        n_samples: S <= N.
        weights: optional (B, N) non-negative; a point's distance to the chosen set is multiplied
            by its weight, so low-weight points are picked late (weight 0: only when nothing else
            is left).
        start_index: first index taken in every batch element.
    Returns:
        (B, S) int64 indices.
    """
    _check(points, n_samples)
    B, N, _ = points.shape
    pts = points.detach()
    idx = torch.empty(B, n_samples, dtype=torch.long, device=pts.device)
    min_dist = torch.full((B, N), float("inf"), dtype=pts.dtype, device=pts.device)
    w = None if weights is None else weights.detach().to(pts.dtype)
    current = torch.full((B,), int(start_index), dtype=torch.long, device=pts.device)
    batch = torch.arange(B, device=pts.device)
    for s in range(n_samples):
        idx[:, s] = current
        centre = pts[batch, current]  # (B, 3)
        d = ((pts - centre[:, None, :]) ** 2).sum(-1)
        min_dist = torch.minimum(min_dist, d)
        score = min_dist if w is None else min_dist * w
        # already chosen points have min_dist 0; push them below everything else
        score = score.masked_fill(min_dist <= 0, -1.0)
        current = torch.argmax(score, dim=1)
    return idx


def fps_naive(points: np.ndarray, n_samples: int, *, weights: np.ndarray | None = None,
              start_index: int = 0) -> np.ndarray:
    """Reference FPS of one cloud (N, 3) -> (S,) int64, written as the textbook double loop."""
    points = np.asarray(points, dtype=np.float64)
    N = len(points)
    chosen = [int(start_index)]
    min_dist = np.full(N, np.inf)
    for _ in range(1, n_samples):
        last = points[chosen[-1]]
        for i in range(N):
            d = float(np.sum((points[i] - last) ** 2))
            if d < min_dist[i]:
                min_dist[i] = d
        best, best_score = -1, -np.inf
        for i in range(N):
            if min_dist[i] <= 0:
                score = -1.0
            else:
                score = min_dist[i] * (1.0 if weights is None else float(weights[i]))
            if score > best_score:
                best, best_score = i, score
        chosen.append(best)
    return np.asarray(chosen, dtype=np.int64)


def farthest_point_sample(points: torch.Tensor | np.ndarray, n_samples: int, *,
                          weights: torch.Tensor | np.ndarray | None = None,
                          start_index: int = 0) -> torch.Tensor | np.ndarray:
    """FPS indices, dispatching to the fastest implementation for the inputs.

    Args:
        points: (N, 3) or (B, N, 3), numpy or torch (any device).
        n_samples: S.
        weights: optional (N,) / (B, N) per-point weights (see :func:`fps_torch`).
        start_index: first index taken.
    Returns:
        (S,) or (B, S) int64 indices of the same kind (numpy/torch, device) as ``points``.
    """
    is_numpy = isinstance(points, np.ndarray)
    pts = torch.from_numpy(np.ascontiguousarray(points)) if isinstance(points, np.ndarray) else points
    single = pts.dim() == 2
    if single:
        pts = pts[None]
    _check(pts, n_samples)
    w = None
    if weights is not None:
        w = torch.as_tensor(np.asarray(weights) if isinstance(weights, np.ndarray) else weights,
                            device=pts.device)
        if single:
            w = w[None]
        if w.shape != pts.shape[:2]:
            raise SamplingError(f"fps: weights shape {tuple(w.shape)} != points {tuple(pts.shape[:2])}")
    if w is None and pts.device.type == "cpu" and _fpsample is not None:
        arr = pts.detach().to(torch.float32).numpy()
        if arr.shape[1] >= BUCKET_MIN_POINTS:
            def one(cloud: np.ndarray) -> np.ndarray:
                return _fpsample.bucket_fps_kdline_sampling(cloud, n_samples, h=5, start_idx=start_index)
        else:
            def one(cloud: np.ndarray) -> np.ndarray:
                return _fpsample.fps_sampling(cloud, n_samples, start_idx=start_index)
        out = np.stack([np.asarray(one(arr[b]), dtype=np.int64) for b in range(arr.shape[0])])
        idx = torch.from_numpy(out)
    else:
        idx = fps_torch(pts, n_samples, weights=w, start_index=start_index)
    if single:
        idx = idx[0]
    return idx.numpy() if is_numpy else idx
