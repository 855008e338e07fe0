"""BALM-style plane BA: recovers perturbed poses on a synthetic planar scene (m and deg)."""
from __future__ import annotations

import numpy as np
import pytest

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.eval.metrics import pose_errors
from dsmnet_ros.geometry.se3 import exp_se3, invert, transform_points
from dsmnet_ros.pipeline.backend import Window, make_backend
from dsmnet_ros.pipeline.backends.balm import BalmOptions, _world_points, extract_planes, plane_cost


def _room(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) points on the six faces of a 6 x 5 x 3 m box plus a tilted ramp (world frame)."""
    half = np.array([3.0, 2.5, 1.5])
    face = rng.integers(0, 7, size=n)
    pts = rng.uniform(-1, 1, size=(n, 3)) * half
    for axis in range(3):
        for sign_i, sign in enumerate((-1.0, 1.0)):
            sel = face == 2 * axis + sign_i
            pts[sel, axis] = sign * half[axis]
    ramp = face == 6
    u = rng.uniform(-1, 1, size=(int(ramp.sum()), 2))
    pts[ramp] = np.column_stack([u[:, 0] * 1.5, u[:, 1] * 1.5, 0.4 * u[:, 0] + 0.3 * u[:, 1]])
    return pts


def _window(seed: int, K: int = 5, rot_deg: float = 1.5, trans_m: float = 0.06, noise: float = 0.005):
    rng = np.random.default_rng(seed)
    T_gt = np.stack([exp_se3([0, 0, 0.05 * k, 0.3 * k, 0.1 * k, 0.0]) for k in range(K)])
    clouds = []
    for T in T_gt:
        world = _room(rng, 4000)
        sensor = transform_points(invert(T), world) + rng.normal(scale=noise, size=world.shape)
        clouds.append(sensor.astype(np.float32))
    T_prior = T_gt.copy()
    for k in range(1, K):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        shift = rng.normal(size=3)
        shift *= trans_m / np.linalg.norm(shift)
        T_prior[k] = exp_se3(np.concatenate([axis * np.radians(rot_deg), shift])) @ T_gt[k]
    window = Window(stamps_ns=np.arange(K, dtype=np.int64) * 100_000_000, points_sensor=clouds,
                    T_world_sensor=T_prior)
    return window, T_gt


def test_balm_recovers_perturbed_poses():
    window, T_gt = _window(seed=0)
    before = pose_errors(window.T_world_sensor, T_gt)
    assert before.mean_E_t_m > 0.04  # the perturbation is real
    result = make_backend("balm", {"voxel_size": 1.0, "max_iterations": 20}).refine(window)
    after = pose_errors(result.T_world_sensor, T_gt)
    np.testing.assert_allclose(result.T_world_sensor[0], T_gt[0], atol=1e-12)  # gauge frame fixed
    assert after.E_t_m.max() < 0.01, after.E_t_m
    assert after.E_R_deg.max() < 0.15, after.E_R_deg
    assert result.info["cost_final"] < 0.2 * result.info["cost_initial"]
    assert result.points_world.shape == (sum(len(p) for p in window.points_sensor), 3)


def test_balm_keeps_n_fixed_frames():
    window, T_gt = _window(seed=1, K=4)
    window.n_fixed = 2
    window.T_world_sensor[1] = T_gt[1]  # the overlap frames are already refined
    result = make_backend("balm", {"voxel_size": 1.0}).refine(window)
    np.testing.assert_allclose(result.T_world_sensor[:2], T_gt[:2], atol=1e-12)
    after = pose_errors(result.T_world_sensor[2:], T_gt[2:])
    assert after.E_t_m.max() < 0.01 and after.E_R_deg.max() < 0.15


def test_planes_found_and_cost_is_lowest_at_the_truth():
    window, T_gt = _window(seed=2, K=3, noise=0.0)
    clouds = [np.asarray(p, float) for p in window.points_sensor]
    features = extract_planes(clouds, T_gt, BalmOptions(voxel_size=1.0))
    assert features.n_voxels > 50
    assert set(np.unique(features.frame)) == {0, 1, 2}
    cost_truth = plane_cost(_world_points(features, T_gt), features.voxel, features.n_voxels)
    cost_prior = plane_cost(_world_points(features, window.T_world_sensor), features.voxel, features.n_voxels)
    # noise-free planes: only voxels that straddle a box edge keep a residual at the truth
    assert cost_truth < 0.1 * cost_prior, (cost_truth, cost_prior)


def test_non_planar_cloud_yields_no_features_and_unchanged_poses():
    rng = np.random.default_rng(4)
    clouds = [rng.uniform(-1, 1, size=(2000, 3)).astype(np.float32) for _ in range(3)]
    poses = np.stack([exp_se3([0, 0, 0, 0.01 * k, 0, 0]) for k in range(3)])
    window = Window(np.arange(3, dtype=np.int64), clouds, poses.copy())
    result = make_backend("balm", {"voxel_size": 2.0, "max_depth": 0}).refine(window)
    assert result.info["n_planes"] == 0
    np.testing.assert_array_equal(result.T_world_sensor, poses)


@pytest.mark.parametrize("bad", [{"voxel_size": 0.0}, {"planarity_ratio": 2.0}, {"max_iterations": 0},
                                 {"min_points_per_voxel": 1}, {"max_depth": -1}])
def test_bad_options_name_the_field(bad):
    field = next(iter(bad))
    with pytest.raises(ConfigError, match=f"backend.balm.{field}"):
        make_backend("balm", bad)


def test_plane_cost_matches_a_per_voxel_eigenvalue_reference():
    rng = np.random.default_rng(6)
    points = rng.normal(size=(300, 3))
    voxel = rng.integers(0, 7, size=300)
    expected = 0.0
    for v in range(7):
        q = points[voxel == v]
        expected += len(q) * np.linalg.eigvalsh(np.cov(q.T, bias=True))[0]
    assert plane_cost(points, voxel, 7) == pytest.approx(expected, rel=1e-10)
