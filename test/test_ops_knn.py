"""kNN, ball query and Chamfer agree with their loop references."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dsmnet_ros.geometry.chamfer import chamfer_distance, chamfer_naive
from dsmnet_ros.geometry.knn import KnnError, ball_query, ball_query_naive, knn_naive, knn_points, knn_points_dense

torch.set_num_threads(1)
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def _pair(seed: int, n: int = 150, m: int = 90):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, 3)).astype(np.float32), rng.uniform(-1, 1, (m, 3)).astype(np.float32)


def test_knn_matches_naive():
    points, query = _pair(0)
    d_ref, i_ref = knn_naive(query, points, 8)
    res = knn_points(torch.from_numpy(query)[None], torch.from_numpy(points)[None], 8)
    np.testing.assert_array_equal(res.idx[0].numpy(), i_ref)
    np.testing.assert_allclose(res.dists_sq[0].numpy(), d_ref, atol=1e-5)
    dense = knn_points_dense(torch.from_numpy(query)[None], torch.from_numpy(points)[None], 8)
    np.testing.assert_array_equal(dense.idx[0].numpy(), i_ref)
    np.testing.assert_allclose(dense.dists_sq[0].numpy(), d_ref, atol=1e-5)


def test_knn_distances_carry_gradients():
    points, query = _pair(5)
    q = torch.from_numpy(query)[None].double().requires_grad_(True)
    res = knn_points(q, torch.from_numpy(points)[None].double(), 1)
    res.dists_sq.sum().backward()
    nearest = points[res.idx[0, :, 0].numpy()]
    np.testing.assert_allclose(q.grad[0].numpy(), 2 * (query - nearest), atol=1e-5)


def test_ball_query_matches_naive():
    points, _ = _pair(1)
    q = points[:40]
    ref = ball_query_naive(q, points, 0.3, 12)
    got = ball_query(torch.from_numpy(q)[None], torch.from_numpy(points)[None], 0.3, 12)[0].numpy()
    np.testing.assert_array_equal(got, ref)
    assert np.all(got[:, 0] == np.arange(40))  # each query point is its own nearest neighbour


def test_chamfer_matches_naive_and_is_zero_on_itself():
    a, b = _pair(2)
    got = chamfer_distance(torch.from_numpy(a)[None].double(), torch.from_numpy(b)[None].double())
    assert got.cd.item() == pytest.approx(chamfer_naive(a, b), rel=1e-9)
    same = chamfer_distance(torch.from_numpy(a)[None], torch.from_numpy(a)[None])
    assert same.cd.item() == pytest.approx(0.0, abs=1e-6)  # float32 expansion round-off


def test_knn_rejects_bad_k():
    points, query = _pair(3)
    with pytest.raises(KnnError, match="k=500"):
        knn_points(torch.from_numpy(query)[None], torch.from_numpy(points)[None], 500)


@CUDA
def test_cuda_matches_cpu():
    a, b = _pair(4)
    ta, tb = torch.from_numpy(a)[None], torch.from_numpy(b)[None]
    cpu = knn_points(tb, ta, 5)
    gpu = knn_points(tb.cuda(), ta.cuda(), 5)
    np.testing.assert_array_equal(gpu.idx.cpu().numpy(), cpu.idx.numpy())
    assert chamfer_distance(ta.cuda(), tb.cuda()).cd.item() == pytest.approx(chamfer_distance(ta, tb).cd.item(),
                                                                             rel=1e-4)
