"""Rigid estimation from correspondences: weighted SVD (Kabsch) and RANSAC.

* :func:`weighted_svd` - batched, differentiable weighted Kabsch; the training path of PCR.
* :func:`ransac_rigid` - hypotheses from random minimal sets of 3 correspondences, all scored in
  one batched pass (inlier count, weighted), the best one refined by weighted SVD on its inliers.
  The inference path of PCR.
* :func:`ransac_naive` - one-hypothesis-at-a-time numpy reference that, given the same minimal
  sets, must pick the same transform.

Every transform returned is ``T_target_source`` (maps source points onto the target).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from dsmnet_ros.errors import DsmnetError


class RigidEstimationError(DsmnetError):
    """Bad input to a rigid estimator (shapes, counts)."""


class RansacResult(NamedTuple):
    """T_target_source: (4, 4); inliers: (N,) bool of the refined model; n_inliers: int;
    sample_indices: (H, 3) int64 minimal sets that were tried."""

    T_target_source: torch.Tensor
    inliers: torch.Tensor
    n_inliers: int
    sample_indices: torch.Tensor


def weighted_svd(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None,
                 eps: float = 1e-9) -> torch.Tensor:
    """Weighted least-squares rigid transform, batched.

    Args:
        source: (B, N, 3) points p_i.
        target: (B, N, 3) corresponding points q_i.
        weights: (B, N) non-negative (None: uniform).
    Returns:
        (B, 4, 4) T_target_source minimising sum_i w_i |R p_i + t - q_i|^2, in the inputs' dtype.
        Differentiable (SVD backward) as long as the weighted covariance is not degenerate.
    """
    if source.shape != target.shape or source.dim() != 3 or source.shape[-1] != 3:
        raise RigidEstimationError(f"weighted_svd: source {tuple(source.shape)} / target "
                                   f"{tuple(target.shape)} must be equal (B, N, 3)")
    B, N, _ = source.shape
    if weights is None:
        weights = torch.ones(B, N, dtype=source.dtype, device=source.device)
    w = weights / weights.sum(1, keepdim=True).clamp_min(eps)
    mu_s = (w[..., None] * source).sum(1)
    mu_t = (w[..., None] * target).sum(1)
    cov = ((source - mu_s[:, None]) * w[..., None]).transpose(1, 2) @ (target - mu_t[:, None])
    # a tiny isotropic term keeps the SVD backward finite on exactly degenerate inputs
    cov = cov + eps * torch.eye(3, dtype=cov.dtype, device=cov.device)
    U, _, Vh = torch.linalg.svd(cov)
    V = Vh.transpose(1, 2)
    det = torch.det(V @ U.transpose(1, 2))
    D = torch.diag_embed(torch.stack([torch.ones_like(det), torch.ones_like(det), torch.sign(det)], -1))
    R = V @ D @ U.transpose(1, 2)
    t = mu_t - (R @ mu_s[..., None])[..., 0]
    T = torch.zeros(B, 4, 4, dtype=source.dtype, device=source.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _kabsch_np(p: np.ndarray, q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    w = np.ones(len(p)) if w is None else np.asarray(w, dtype=np.float64)
    w = w / max(w.sum(), 1e-12)
    mp, mq = w @ p, w @ q
    H = ((p - mp) * w[:, None]).T @ (q - mq)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mq - R @ mp
    return T


def ransac_rigid(source: torch.Tensor, target: torch.Tensor, *, weights: torch.Tensor | None = None,
                 n_hypotheses: int = 256, inlier_threshold: float = 0.05,
                 sample_indices: torch.Tensor | None = None,
                 generator: torch.Generator | None = None) -> RansacResult:
    """RANSAC over putative correspondences source[i] <-> target[i], then weighted-SVD refinement.

    Args:
        source: (N, 3) source points.
        target: (N, 3) their putative matches.
        weights: (N,) correspondence confidences (e.g. the significance map R); they bias the
            minimal-set sampling and weight the inlier score and the refinement.
        n_hypotheses: H minimal sets of 3 tried in one batch.
        inlier_threshold: residual distance below which a correspondence is an inlier.
        sample_indices: (H, 3) minimal sets to use instead of random ones (tests).
        generator: torch RNG for reproducible sampling (on the inputs' device).
    Returns:
        RansacResult; the transform is float64 when the inputs are, else their dtype.
    """
    if source.dim() != 2 or source.shape != target.shape or source.shape[-1] != 3:
        raise RigidEstimationError(f"ransac: source {tuple(source.shape)} / target {tuple(target.shape)} "
                                   "must be equal (N, 3)")
    N = source.shape[0]
    if N < 3:
        raise RigidEstimationError(f"ransac: needs >= 3 correspondences, got {N}")
    w = torch.ones(N, dtype=source.dtype, device=source.device) if weights is None else weights.to(source.dtype)
    if sample_indices is None:
        probs = (w.clamp_min(0) + 1e-6).expand(n_hypotheses, N)
        if generator is not None and generator.device != probs.device:  # a CPU generator drives CUDA runs too
            sample_indices = torch.multinomial(probs.cpu(), 3, replacement=False, generator=generator).to(probs.device)
        else:
            sample_indices = torch.multinomial(probs, 3, replacement=False, generator=generator)
    Ts = weighted_svd(source[sample_indices], target[sample_indices])  # (H, 4, 4)
    moved = source[None] @ Ts[:, :3, :3].transpose(1, 2) + Ts[:, None, :3, 3]  # (H, N, 3)
    resid = (moved - target[None]).norm(dim=-1)
    inl = resid < inlier_threshold
    score = (inl.to(w.dtype) * w[None]).sum(1)
    best = int(torch.argmax(score))  # first maximum: the same rule as the reference
    inliers = inl[best]
    T = Ts[best]
    if int(inliers.sum()) >= 3:
        T = weighted_svd(source[inliers][None], target[inliers][None], w[inliers][None])[0]
        moved = source @ T[:3, :3].T + T[:3, 3]
        inliers = (moved - target).norm(dim=-1) < inlier_threshold
    return RansacResult(T, inliers, int(inliers.sum()), sample_indices)


def ransac_naive(source: np.ndarray, target: np.ndarray, sample_indices: np.ndarray, *,
                 weights: np.ndarray | None = None, inlier_threshold: float = 0.05) -> np.ndarray:
    """Reference RANSAC (loops, numpy float64) over the given (H, 3) minimal sets -> (4, 4)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    best_T, best_score, best_inl = None, -1.0, None
    for sample in np.asarray(sample_indices):
        T = _kabsch_np(source[sample], target[sample])
        resid = np.linalg.norm(source @ T[:3, :3].T + T[:3, 3] - target, axis=1)
        inl = resid < inlier_threshold
        score = float((inl * w).sum())
        if score > best_score:
            best_T, best_score, best_inl = T, score, inl
    if best_T is None or best_inl is None:
        raise RigidEstimationError("ransac_naive: no minimal sets given")
    if best_inl.sum() >= 3:
        best_T = _kabsch_np(source[best_inl], target[best_inl], w[best_inl])
    return best_T
