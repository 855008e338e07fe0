"""MLS backend: measurable denoising on analytic surfaces, poses unchanged, option validation."""
from __future__ import annotations

import numpy as np
import pytest

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import exp_se3, invert, transform_points
from dsmnet_ros.pipeline.backend import Window, make_backend
from dsmnet_ros.pipeline.backends.mls import MlsOptions, mls_project


def _noisy_sphere(rng: np.random.Generator, n: int, radius: float, noise: float) -> np.ndarray:
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * (radius + rng.normal(scale=noise, size=(n, 1)))


def test_mls_denoises_plane_by_a_large_factor():
    rng = np.random.default_rng(0)
    n = 4000
    xy = rng.uniform(-0.5, 0.5, size=(n, 2))
    z = rng.normal(scale=0.01, size=n)
    points = np.column_stack([xy, z])
    projected, n_used = mls_project(points, MlsOptions(search_radius=0.08, max_neighbors=60))
    rms_before = np.sqrt(np.mean(points[:, 2] ** 2))
    interior = np.all(np.abs(xy) < 0.4, axis=1)
    rms_after = np.sqrt(np.mean(projected[interior, 2] ** 2))
    assert rms_after < rms_before / 4, (rms_before, rms_after)
    assert np.all(n_used[interior] >= 4)


def test_mls_denoises_sphere_and_keeps_its_radius():
    rng = np.random.default_rng(1)
    radius, noise = 0.5, 0.01
    points = _noisy_sphere(rng, 6000, radius, noise)
    projected, _ = mls_project(points, MlsOptions(search_radius=0.08, max_neighbors=60, polynomial_order=2))
    err_before = np.abs(np.linalg.norm(points, axis=1) - radius)
    err_after = np.abs(np.linalg.norm(projected, axis=1) - radius)
    assert np.sqrt(np.mean(err_after**2)) < np.sqrt(np.mean(err_before**2)) / 2.5
    # a quadric fit follows the curvature: no systematic shrinkage beyond 2 mm
    assert abs(np.mean(np.linalg.norm(projected, axis=1)) - radius) < 0.002


def test_quadric_beats_plane_on_a_curved_surface():
    rng = np.random.default_rng(2)
    radius = 0.15  # strongly curved relative to the search radius
    points = _noisy_sphere(rng, 6000, radius, 0.004)
    errs = {}
    for order in (0, 2):
        projected, _ = mls_project(points, MlsOptions(search_radius=0.05, polynomial_order=order, max_neighbors=60))
        errs[order] = np.abs(np.linalg.norm(projected, axis=1) - radius).mean()
    assert errs[2] < 0.7 * errs[0], errs


def test_backend_accumulates_in_world_and_keeps_poses():
    rng = np.random.default_rng(3)
    points_world = _noisy_sphere(rng, 3000, 0.5, 0.01)
    poses = np.stack([exp_se3([0, 0, 0.1 * k, 0.05 * k, 0, 2.0]) for k in range(3)])
    parts = np.array_split(points_world, 3)
    window = Window(stamps_ns=np.arange(3, dtype=np.int64) * 100_000_000,
                    points_sensor=[transform_points(invert(T), p).astype(np.float32) for T, p in zip(poses, parts)],
                    T_world_sensor=poses.copy())
    backend = make_backend("mls", {"search_radius": 0.08, "max_neighbors": 60})
    result = backend.refine(window)
    np.testing.assert_array_equal(result.T_world_sensor, poses)
    assert result.points_world.shape == (3000, 3) and result.points_world.dtype == np.float32
    assert result.confidence.shape == (3000,)
    assert np.all((result.confidence >= 0) & (result.confidence <= 1))
    err_after = np.abs(np.linalg.norm(result.points_world, axis=1) - 0.5)
    err_before = np.abs(np.linalg.norm(points_world, axis=1) - 0.5)
    assert err_after.mean() < err_before.mean() / 2


def test_isolated_points_are_left_in_place():
    points = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], dtype=float)
    projected, n_used = mls_project(points, MlsOptions(search_radius=0.5))
    np.testing.assert_array_equal(projected, points)
    assert np.all(n_used == 0)


@pytest.mark.parametrize("bad", [{"search_radius": 0.0}, {"polynomial_order": 3}, {"min_neighbors": 2},
                                 {"max_neighbors": 2}, {"voxel_size": -1.0}])
def test_bad_options_name_the_field(bad):
    field = next(iter(bad))
    with pytest.raises(ConfigError, match=f"backend.mls.{field}"):
        make_backend("mls", bad)


def _naive_mls(points: np.ndarray, opts: MlsOptions) -> np.ndarray:
    """Point-by-point reference: ball query, weighted plane frame, weighted polynomial lstsq."""
    out = points.copy()
    h2 = (opts.gauss_scale * opts.search_radius) ** 2
    for i, p in enumerate(points):
        d = np.linalg.norm(points - p, axis=1)
        idx = np.flatnonzero(d <= opts.search_radius)
        idx = idx[np.argsort(d[idx], kind="stable")][: opts.max_neighbors]
        if len(idx) < opts.min_neighbors:
            continue
        q = points[idx]
        w = np.exp(-d[idx] ** 2 / h2)
        c = (w[:, None] * q).sum(0) / w.sum()
        cov = ((q - c).T * w) @ (q - c) / w.sum()
        _, vec = np.linalg.eigh(cov)
        n, v, u = vec[:, 0], vec[:, 1], vec[:, 2]
        x, y, z = (q - c) @ u, (q - c) @ v, (q - c) @ n
        A = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
        coef, *_ = np.linalg.lstsq(A * np.sqrt(w)[:, None], z * np.sqrt(w), rcond=None)
        px, py = (p - c) @ u, (p - c) @ v
        out[i] = c + px * u + py * v + np.array([1, px, py, px * px, px * py, py * py]) @ coef * n
    return out


def test_vectorised_mls_matches_the_naive_reference():
    rng = np.random.default_rng(5)
    points = _noisy_sphere(rng, 400, 0.3, 0.005)
    opts = MlsOptions(search_radius=0.12, max_neighbors=25, polynomial_order=2)
    fast, _ = mls_project(points, opts)
    # eigenvector signs may differ (the projection does not depend on them); the fast path's tiny
    # ridge term moves points by micrometres
    np.testing.assert_allclose(fast, _naive_mls(points, opts), atol=2e-5)
    assert np.abs(fast - points).max() > 1e-3  # and the points did move
