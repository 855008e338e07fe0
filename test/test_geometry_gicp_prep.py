"""geometry.gicp_prep: prepared small_gicp clouds give exactly the numpy overload's result."""
from __future__ import annotations

import numpy as np

from dsmnet_ros.geometry import gicp_prep
from dsmnet_ros.geometry.se3 import exp_se3, transform_points


def _scene(rng: np.random.Generator) -> np.ndarray:
    """A floor, two walls and a pillar: (M, 3) float64."""
    floor = np.c_[rng.uniform(-10, 10, (6000, 2)), rng.normal(0, 0.01, 6000)]
    wall_a = np.c_[rng.uniform(-10, 10, 3000), np.full(3000, 4.0) + rng.normal(0, 0.01, 3000), rng.uniform(0, 3, 3000)]
    wall_b = np.c_[np.full(3000, -6.0) + rng.normal(0, 0.01, 3000), rng.uniform(-10, 10, 3000), rng.uniform(0, 3, 3000)]
    angle = rng.uniform(0, 2 * np.pi, 1500)
    pillar = np.c_[2 + 0.3 * np.cos(angle), -1 + 0.3 * np.sin(angle), rng.uniform(0, 3, 1500)]
    return np.concatenate([floor, wall_a, wall_b, pillar])


def test_prepared_align_is_bit_identical_to_the_numpy_overload():
    import small_gicp

    rng = np.random.default_rng(3)
    target = _scene(rng)
    T_true = exp_se3(np.array([0.0, 0.0, 0.05, 0.4, -0.3, 0.02]))
    source = transform_points(np.linalg.inv(T_true), _scene(rng)[::2])
    prepared_target = gicp_prep.prepare(target, 0.25)
    prepared_source = gicp_prep.prepare(source, 0.25)
    for offset in (np.zeros(6), np.array([0.0, 0.0, 0.1, 0.2, 0.1, 0.0])):
        init = exp_se3(offset)
        raw = small_gicp.align(target, source, init, registration_type="GICP", downsampling_resolution=0.25,
                               max_correspondence_distance=1.0, num_threads=1, max_iterations=30)
        fast = gicp_prep.align(prepared_target, prepared_source, init, max_correspondence_m=1.0, max_iterations=30)
        assert np.array_equal(np.asarray(raw.T_target_source), np.asarray(fast.T_target_source))
        assert (raw.converged, raw.iterations) == (fast.converged, fast.iterations)
    # and it registers: within 2 cm and 0.2 deg of the truth
    result = gicp_prep.align(prepared_target, prepared_source, np.eye(4), max_correspondence_m=1.0, max_iterations=30)
    error = np.linalg.inv(T_true) @ np.asarray(result.T_target_source)
    assert np.linalg.norm(error[:3, 3]) < 0.02
    assert np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1))) < 0.2
