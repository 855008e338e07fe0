"""Vehicle-scale windows in the inference API: the per-frame voxel pre-downsampling (against a
loop reference), the maps carried back to every input point, determinism, and the shipped
weights refining perturbed priors of a street-like hall."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import exp_se3, invert
from dsmnet_ros.model.inference import DSMNetInference, voxel_centroids
from dsmnet_ros.model.weights import SHIPPED_WEIGHTS
from dsmnet_ros.pipeline.backend import make_backend

torch.set_num_threads(1)


def _voxel_reference(points: np.ndarray, corner: np.ndarray, edge: float) -> dict[tuple, np.ndarray]:
    """Voxel cell -> centroid, by a plain loop over the points."""
    members: dict[tuple, list] = {}
    for p in points:
        members.setdefault(tuple(np.floor((p - corner) / edge).astype(int)), []).append(p)
    return {cell: np.mean(pts, axis=0) for cell, pts in members.items()}


def test_voxel_centroids_match_a_loop_and_respect_the_cap():
    rng = np.random.default_rng(3)
    points = rng.uniform(-5, 5, (3000, 3))
    centroids, voxel_of_point, edge = voxel_centroids(points, 400, 0.1)
    assert len(centroids) <= 400 and edge > 0.1
    assert voxel_of_point.shape == (3000,) and voxel_of_point.max() == len(centroids) - 1
    reference = _voxel_reference(points, points.min(0), edge)
    assert len(reference) == len(centroids)
    for i in range(0, 3000, 97):  # each point's centroid is the mean of its cell
        cell = tuple(np.floor((points[i] - points.min(0)) / edge).astype(int))
        np.testing.assert_allclose(centroids[voxel_of_point[i]], reference[cell], atol=1e-9)
    # under the cap: the points come back unchanged
    few = points[:300]
    same, identity, no_edge = voxel_centroids(few, 400, 0.1)
    assert same is few and np.array_equal(identity, np.arange(300)) and no_edge == 0.0


def _hall(rng: np.random.Generator) -> np.ndarray:
    """A 24 x 12 x 4 m hall of planes with round pillars: (M, 3) float64 world points."""
    lo, hi = np.array([-12.0, -6.0, 0.0]), np.array([12.0, 6.0, 4.0])
    faces = []
    for axis in range(3):
        for value in (lo[axis], hi[axis]):
            pts = rng.uniform(lo, hi, (12_000, 3))
            pts[:, axis] = value
            faces.append(pts)
    for x in np.arange(-9.0, 10.0, 3.0):
        for y in (-3.0, 3.0):
            angle = rng.uniform(0, 2 * np.pi, 1500)
            faces.append(np.stack([x + 0.3 * np.cos(angle), y + 0.3 * np.sin(angle), rng.uniform(0, 4, 1500)], 1))
    return np.concatenate(faces)


def _street_window(n_points: int = 8000, seed: int = 0):
    """3 sensor-frame clouds (n_points, 3) of the hall, their true poses (3, 4, 4) and priors
    perturbed by about 1 deg / 10 cm (frame 0 exact)."""
    rng = np.random.default_rng(seed)
    world = _hall(rng)
    truth, priors, clouds = [], [], []
    for k in range(3):
        T_world_sensor = exp_se3(np.array([0.0, 0.0, 0.1 * k, 1.5 * k - 1.5, 0.3 * k, 1.5]))
        local = world @ invert(T_world_sensor)[:3, :3].T + invert(T_world_sensor)[:3, 3]
        pick = rng.choice(len(local), n_points, replace=False)
        clouds.append((local[pick] + rng.normal(0, 0.02, (n_points, 3))).astype(np.float32))
        truth.append(T_world_sensor)
        xi = np.r_[rng.normal(0, np.radians(1.0), 3), rng.normal(0, 0.1, 3)] if k else np.zeros(6)
        priors.append(exp_se3(xi) @ T_world_sensor)
    return clouds, np.array(truth), np.array(priors)


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="shipped weights not present")
def test_vehicle_window_maps_every_point_is_deterministic_and_refines():
    clouds, truth, priors = _street_window()
    model = DSMNetInference.from_weights(None, num_threads=1, max_frame_points=2048)  # T = 2, vehicle windows T = 1
    out = model.refine(clouds, priors, n_fixed=1)
    again = model.refine(clouds, priors, n_fixed=1)
    # pre-downsampled, yet the maps cover every input point, frame by frame
    assert out.timings_s["voxel"] > 0
    assert len(out.maps["R"]) == len(out.maps["S"]) == 3 * 8000
    assert np.array_equal(np.bincount(out.maps["frame"]), [8000, 8000, 8000])
    assert np.all(np.isfinite(out.maps["S"]))
    # one answer per input (the node/offline parity depends on it)
    assert np.array_equal(out.T_world_sensor, again.T_world_sensor)
    assert np.array_equal(out.points_world, again.points_world)
    np.testing.assert_array_equal(out.T_world_sensor[0], priors[0])
    before = [np.linalg.norm(priors[k, :3, 3] - truth[k, :3, 3]) for k in (1, 2)]
    after = [np.linalg.norm(out.T_world_sensor[k, :3, 3] - truth[k, :3, 3]) for k in (1, 2)]
    assert max(after) < 0.04 and max(after) < 0.5 * min(before), (before, after)
    # the refined surface lies on the hall's walls and pillars (analytic distance)
    p = out.points_world.astype(np.float64)
    to_walls = np.min(np.abs(np.stack([p[:, 0] + 12, p[:, 0] - 12, p[:, 1] + 6, p[:, 1] - 6,
                                       p[:, 2], p[:, 2] - 4], 1)), axis=1)
    centres = np.array([(x, y) for x in np.arange(-9.0, 10.0, 3.0) for y in (-3.0, 3.0)])
    to_pillars = np.abs(np.linalg.norm(p[:, None, :2] - centres[None], axis=2) - 0.3).min(1)
    assert np.median(np.minimum(to_walls, to_pillars)) < 0.08  # raw scans: 1.3 cm, before pre-downsampling: 6.4 cm


def test_backend_vehicle_options_are_validated():
    backend = make_backend("dsmnet")
    opts = backend.options
    assert (opts.max_frame_points, opts.vehicle_iterations, opts.patch_points) == (2048, 1, 512)
    for field, bad in (("max_frame_points", 8), ("voxel_m", 0.0), ("vehicle_iterations", -1), ("patch_points", 8)):
        options = type(opts)(**{field: bad})
        with pytest.raises(ConfigError, match=field):
            options.validate()
