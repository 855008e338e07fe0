"""Weighted SVD and RANSAC recover a known transform; RANSAC matches its loop reference."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dsmnet_ros.geometry.ransac import RigidEstimationError, ransac_naive, ransac_rigid, weighted_svd
from dsmnet_ros.geometry.se3 import pose_error

torch.set_num_threads(1)
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def _problem(seed: int, n: int = 200, outlier_fraction: float = 0.4):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    src = rng.uniform(-1, 1, (n, 3))
    tgt = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.002, size=(n, 3))
    n_out = int(n * outlier_fraction)
    tgt[:n_out] = rng.uniform(-2, 2, (n_out, 3))
    return src, tgt, T


def test_weighted_svd_ignores_zero_weight_outliers():
    src, tgt, T = _problem(0)
    w = np.ones(len(src))
    w[:80] = 0.0
    est = weighted_svd(torch.from_numpy(src)[None], torch.from_numpy(tgt)[None], torch.from_numpy(w)[None])[0]
    E_R, E_t = pose_error(est.numpy(), T)
    assert E_R < 0.1 and E_t < 0.005


def test_ransac_recovers_transform_and_matches_naive():
    src, tgt, T = _problem(1)
    gen = torch.Generator().manual_seed(0)
    res = ransac_rigid(torch.from_numpy(src), torch.from_numpy(tgt), n_hypotheses=128,
                       inlier_threshold=0.02, generator=gen)
    E_R, E_t = pose_error(res.T_target_source.numpy(), T)
    assert E_R < 0.2 and E_t < 0.005
    assert 110 <= res.n_inliers <= 125  # 120 true inliers
    ref = ransac_naive(src, tgt, res.sample_indices.numpy(), inlier_threshold=0.02)
    np.testing.assert_allclose(res.T_target_source.numpy(), ref, atol=1e-8)


def test_weighted_svd_is_differentiable():
    src, tgt, _ = _problem(2, outlier_fraction=0.0)
    w = torch.ones(1, len(src), dtype=torch.float64, requires_grad=True)
    T = weighted_svd(torch.from_numpy(src)[None], torch.from_numpy(tgt)[None], w)
    T[:, :3, 3].sum().backward()
    assert torch.isfinite(w.grad).all() and w.grad.abs().sum() > 0


def test_ransac_rejects_too_few():
    with pytest.raises(RigidEstimationError, match=">= 3"):
        ransac_rigid(torch.zeros(2, 3), torch.zeros(2, 3))


@CUDA
def test_cuda_ransac():
    src, tgt, T = _problem(3)
    res = ransac_rigid(torch.from_numpy(src).cuda(), torch.from_numpy(tgt).cuda(), inlier_threshold=0.02)
    E_R, E_t = pose_error(res.T_target_source.cpu().numpy(), T)
    assert E_R < 0.2 and E_t < 0.005
