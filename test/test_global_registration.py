"""The classical coarse stage of PCR (issue 17, large misalignment): FPFH-style descriptors,
mutual matches and RANSAC (dsmnet_ros/geometry/features.py), and PCR using it when a correction
of any size is allowed.

The pairs are two simulated VLP-16 views of one training-seed object (the dataset generator's
small regime, brought into the target frame by its ground truth) with the source then turned by
120 deg about (1, 1, 1) and shifted by 23 cm: a known transform far outside any refiner's basin.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dsmnet_ros.geometry import features
from dsmnet_ros.geometry.features import (
    GlobalRegistrationParams,
    estimate_normals,
    fpfh,
    global_registration,
    match_descriptors,
)
from dsmnet_ros.geometry.se3 import invert, make_T, pose_error, transform_points
from dsmnet_ros.model.config import PCRConfig
from dsmnet_ros.model.data import RegistrationData
from dsmnet_ros.model.inference import DSMNetInference
from dsmnet_ros.sim.datasets import generate_registration_set

T_BIG = make_T(Rotation.from_rotvec(np.radians(120.0) * np.ones(3) / np.sqrt(3.0)).as_matrix(),
               np.array([0.1, -0.2, 0.05]))
#: (index in the generated set, object): views with structure enough for the descriptors
PAIRS = ((0, "quadruped"), (8, "bicycle"))


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """object -> (source moved by the inverse of T_BIG, target), both (N, 3) metres, distinct points."""
    out = tmp_path_factory.mktemp("global_pairs")
    generate_registration_set(out, n_pairs=9, regime="small", seeds=range(500, 501), rng_seed=3, pairs_per_object=1)
    data = RegistrationData.load(out)
    names = np.load(out / "pairs.npz")["object_name"]
    found = {}
    for index, name in PAIRS:
        assert names[index] == name, "the simulator's object order changed: update PAIRS"
        source = np.unique(np.asarray(data.source[index], dtype=np.float64), axis=0)
        target = np.unique(np.asarray(data.target[index], dtype=np.float64), axis=0)
        in_target = transform_points(data.T_target_source[index], source)
        found[name] = (transform_points(invert(T_BIG), in_target), target)
    return found


def _normalised(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    centre = target.mean(0)
    scale = float(np.sqrt(((target - centre) ** 2).sum(1).mean()))
    return (source - centre) / scale, (target - centre) / scale, centre, scale


def _to_metres(T_n: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = T_n[:3, :3]
    T[:3, 3] = centre - T_n[:3, :3] @ centre + scale * T_n[:3, 3]
    return T


def _coarse_error(source: np.ndarray, target: np.ndarray, seed: int = 0) -> tuple[float, float]:
    src_n, tgt_n, centre, scale = _normalised(source, target)
    result = global_registration(src_n, tgt_n, seed=seed)[0]
    return pose_error(_to_metres(result.T_target_source, centre, scale), T_BIG)


@pytest.mark.parametrize("name", [name for _, name in PAIRS])
def test_the_coarse_stage_recovers_a_120_degree_turn(pairs, name):
    source, target = pairs[name]
    assert pose_error(np.eye(4), T_BIG)[0] == pytest.approx(120.0, abs=1e-6)
    e_r, e_t = _coarse_error(source, target)
    assert e_r < 5.0 and e_t < 0.06, f"{name}: coarse stage off by {e_r:.1f} deg / {100 * e_t:.1f} cm"


def test_a_broken_descriptor_does_not_recover_it(pairs, monkeypatch):
    """The recovery above comes from the descriptors: with their rows shuffled (each point gets
    another point's histogram) the same RANSAC finds no model near the truth."""
    real = features.fpfh

    def shuffled(points, normals, radius, **kwargs):
        desc = real(points, normals, radius, **kwargs)
        return desc[np.random.default_rng(1).permutation(len(desc))]

    monkeypatch.setattr(features, "fpfh", shuffled)
    for _, name in PAIRS:
        e_r, _ = _coarse_error(*pairs[name])
        assert e_r > 20.0, f"{name}: shuffled descriptors still gave {e_r:.1f} deg"


def test_descriptors_are_rotation_invariant():
    rng = np.random.default_rng(0)
    # a structured synthetic shape: three faces of a box and a rod, noisy
    faces = [np.c_[rng.uniform(-1, 1, (300, 2)), np.full(300, -1.0)],
             np.c_[rng.uniform(-1, 1, 300), np.full(300, -1.0), rng.uniform(-1, 1, 300)],
             np.c_[np.full(300, -1.0), rng.uniform(-1, 1, (300, 2))],
             np.c_[rng.normal(0.3, 0.03, (200, 2)), rng.uniform(-1, 1.5, 200)]]
    points = np.concatenate(faces) + rng.normal(0, 0.005, (1100, 3))
    T = make_T(Rotation.from_rotvec([0.4, -2.0, 1.1]).as_matrix(), np.array([3.0, -1.0, 0.5]))
    moved = transform_points(T, points)
    n0, v0 = estimate_normals(points, 0.3)
    n1, v1 = estimate_normals(moved, 0.3)
    assert v0.mean() > 0.95 and np.array_equal(v0, v1)
    np.testing.assert_allclose(n1, n0 @ T[:3, :3].T, atol=1e-6)
    d0, d1 = fpfh(points, n0, 0.75), fpfh(moved, n1, 0.75)
    assert d0.shape == (1100, 33)
    np.testing.assert_allclose(d0.reshape(-1, 3, 11).sum(-1), 1.0, atol=1e-9)
    # a value exactly on a bin edge may flip bins under rounding: all but a few rows agree
    assert np.mean(np.abs(d0 - d1).max(1) < 1e-6) > 0.99
    # and they discriminate: a point's nearest descriptor in the moved copy is mostly itself
    matches = match_descriptors(d0, d1, mutual=False)
    assert np.mean(matches[:, 0] == matches[:, 1]) > 0.9


def test_the_coarse_stage_is_deterministic(pairs):
    src_n, tgt_n, _, _ = _normalised(*pairs["quadruped"])
    params = GlobalRegistrationParams(n_models=3)
    a = global_registration(src_n, tgt_n, params, seed=4)
    b = global_registration(src_n, tgt_n, params, seed=4)
    assert len(a) == len(b) >= 1
    for ra, rb in zip(a, b):
        assert np.array_equal(ra.T_target_source, rb.T_target_source) and ra.score == rb.score
    scores = [r.score for r in a]
    assert scores == sorted(scores, reverse=True)


def test_params_are_checked():
    with pytest.raises(features.FeatureError):
        GlobalRegistrationParams(edge_ratio=0.0).check()
    with pytest.raises(features.FeatureError):
        GlobalRegistrationParams(n_models=0).check()
    with pytest.raises(features.FeatureError):
        estimate_normals(np.zeros((2, 3)), 0.3)


def test_pcr_uses_the_coarse_stage_only_when_large_corrections_are_allowed(pairs):
    """Through the inference API (shipped weights): with max_correction_deg = 180 the window's
    frame 1 comes back within a few degrees of the truth; with the refiner's default (10 deg) the
    stage is off and the 120 deg prior stays wrong."""
    assert not PCRConfig().max_correction_deg >= PCRConfig().global_min_correction_deg
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model = DSMNetInference.from_weights(iterations=1)
        pcr = model.model.pcr
        eye2 = np.repeat(np.eye(4)[None], 2, axis=0)
        for name in ("quadruped", "bicycle"):
            source, target = pairs[name]
            frames = [target.astype(np.float32), source.astype(np.float32)]
            pcr.config.max_correction_deg = 10.0
            assert not pcr.global_stage
            kept = model.refine(frames, eye2, n_fixed=1).T_world_sensor[1]
            assert pose_error(kept, T_BIG)[0] > 90.0
            pcr.config.max_correction_deg = 180.0
            assert pcr.global_stage
            found = model.refine(frames, eye2, n_fixed=1).T_world_sensor[1]
            e_r, e_t = pose_error(found, T_BIG)
            assert e_r < 5.0 and e_t < 0.05, f"{name}: {e_r:.1f} deg / {100 * e_t:.1f} cm"
    finally:
        torch.set_num_threads(threads)
