"""FPS: compiled / torch / naive implementations agree; weights steer the choice."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dsmnet_ros.geometry.fps import SamplingError, farthest_point_sample, fps_naive, fps_torch

torch.set_num_threads(1)
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def _cloud(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)


def test_torch_matches_naive_and_compiled():
    pts = _cloud(300, 0)
    ref = fps_naive(pts, 40)
    got_torch = fps_torch(torch.from_numpy(pts)[None], 40)[0].numpy()
    got_compiled = farthest_point_sample(pts, 40)
    np.testing.assert_array_equal(got_torch, ref)
    np.testing.assert_array_equal(got_compiled, ref)


def test_weighted_matches_naive_and_avoids_zero_weight_points():
    pts = _cloud(200, 1)
    weights = np.ones(200, dtype=np.float32)
    weights[100:] = 0.0
    ref = fps_naive(pts, 60, weights=weights)
    got = farthest_point_sample(torch.from_numpy(pts), 60, weights=torch.from_numpy(weights)).numpy()
    np.testing.assert_array_equal(got, ref)
    assert np.all(got < 100)


def test_batched_and_errors():
    pts = torch.from_numpy(np.stack([_cloud(100, 2), _cloud(100, 3)]))
    idx = farthest_point_sample(pts, 10)
    assert idx.shape == (2, 10)
    for b in range(2):
        assert len(set(idx[b].tolist())) == 10
    with pytest.raises(SamplingError, match="n_samples"):
        farthest_point_sample(pts, 101)


@CUDA
def test_cuda_matches_cpu():
    pts = torch.from_numpy(_cloud(500, 4))[None]
    np.testing.assert_array_equal(fps_torch(pts.cuda(), 50).cpu().numpy(), fps_torch(pts, 50).numpy())


def test_bucket_path_for_large_clouds_covers_like_exact_fps():
    from scipy.spatial import cKDTree

    from dsmnet_ros.geometry.fps import BUCKET_MIN_POINTS

    pts = _cloud(BUCKET_MIN_POINTS + 500, 5)
    fast = farthest_point_sample(pts, 256)
    exact = fps_torch(torch.from_numpy(pts)[None], 256)[0].numpy()
    assert len(set(fast.tolist())) == 256

    def covering_radius(idx):
        return cKDTree(pts[idx]).query(pts)[0].max()

    assert covering_radius(fast) <= 1.05 * covering_radius(exact)
