"""Training-set generators: shapes, regimes, ground-truth transforms, manifests, splits, determinism."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import rotation_angle_deg
from dsmnet_ros.sim.datasets import generate_registration_set, generate_sampling_set
from dsmnet_ros.sim.objects import make_object
from dsmnet_ros.sim.splits import EVAL_SEEDS, TRAIN_SEEDS


def _median_nn(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.median(cKDTree(b).query(a)[0]))


@pytest.mark.parametrize("regime", ["small", "large"])
def test_registration_pairs(tmp_path, regime):
    path = generate_registration_set(tmp_path / regime, n_pairs=24, regime=regime, n_points=512, rng_seed=3)
    data = np.load(path)
    assert data["source"].shape == data["target"].shape == (24, 512, 3)
    assert data["source"].dtype == data["target"].dtype == np.float32
    assert data["T_target_source"].shape == (24, 4, 4) and data["T_target_source"].dtype == np.float64
    assert data["object_name"].shape == (24,) and len(set(data["object_name"])) >= 5
    assert all(seed in TRAIN_SEEDS for seed in data["object_seed"])
    angles = np.array([rotation_angle_deg(T[:3, :3]) for T in data["T_target_source"]])
    shifts = np.linalg.norm(data["T_target_source"][:, :3, 3], axis=1)
    if regime == "small":
        assert angles.max() <= 5.0 + 1e-9 and shifts.max() <= 0.2 + 1e-9
    else:
        assert angles.max() <= 180.0 and angles.max() > 60.0 and shifts.max() <= 0.5 + 1e-9
    # the known transform brings the source onto the target (both views of the same object)
    assert data["overlap"].min() >= 0.3
    gains = []
    for src, tgt, T in zip(data["source"], data["target"], data["T_target_source"]):
        aligned = src @ T[:3, :3].T + T[:3, 3]
        gains.append(_median_nn(aligned, tgt) < _median_nn(src, tgt))
        # overlapping partial views: a good share of the aligned source lies on the target
        assert np.mean(cKDTree(tgt).query(aligned)[0] < 0.11) > 0.25
    assert np.mean(gains) > 0.8
    manifest = json.loads((tmp_path / regime / "manifest.json").read_text())
    assert manifest["kind"] == "registration" and manifest["args"]["regime"] == regime
    assert manifest["counts"]["pairs"] == 24 and manifest["split"] == "train"
    assert manifest["sensor"]["name"] == "vlp16" and manifest["noise"]["range_sigma_m"] == 0.03
    assert manifest["seeds"] == {"start": 0, "stop": 1000, "step": 1}


def test_registration_set_is_deterministic_and_eval_split(tmp_path):
    a = np.load(generate_registration_set(tmp_path / "a", n_pairs=6, n_points=256, rng_seed=5))
    b = np.load(generate_registration_set(tmp_path / "b", n_pairs=6, n_points=256, rng_seed=5))
    c = np.load(generate_registration_set(tmp_path / "c", n_pairs=6, n_points=256, rng_seed=6))
    for key in a.files:
        assert np.array_equal(a[key], b[key]), key
    assert not np.array_equal(a["source"], c["source"])
    e = np.load(generate_registration_set(tmp_path / "e", n_pairs=6, n_points=256, seeds=EVAL_SEEDS))
    assert all(seed in EVAL_SEEDS for seed in e["object_seed"])
    assert json.loads((tmp_path / "e" / "manifest.json").read_text())["split"] == "eval"


def test_sampling_sets(tmp_path):
    path = generate_sampling_set(tmp_path, n_sets=6, n_input=1024, n_target=512, rng_seed=1)
    data = np.load(path)
    assert data["input"].shape == (6, 1024, 3) and data["target"].shape == (6, 512, 3)
    assert data["input"].dtype == data["target"].dtype == np.float32
    for name, seed, noisy, clean in zip(data["object_name"], data["object_seed"], data["input"], data["target"]):
        mesh = make_object(str(name), int(seed))
        centre = mesh.bounds.mean(axis=0)
        # a dense sample of the surface (about 1.5 mm apart) stands in for point-to-mesh distance
        surface = cKDTree(trimesh.sample.sample_surface(mesh, 400_000, seed=0)[0] - centre)
        # the target is noise-free: on the surface up to the sample spacing
        assert np.percentile(surface.query(clean)[0], 95) < 0.005
        # the input is noisy (VLP-16: 3 cm) and covers the target's region
        assert 0.01 < np.median(surface.query(noisy)[0]) < 0.06
        assert _median_nn(clean, noisy) < 0.05
        # FPS target: roughly uniform, no duplicate clusters
        spacing = cKDTree(clean).query(clean, k=2)[0][:, 1]
        assert spacing.min() > 0 and np.percentile(spacing, 90) < 4 * np.median(spacing)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["kind"] == "sampling" and manifest["counts"]["sets"] == 6
    assert manifest["target"]["views"] == "same" and manifest["args"]["frames_per_set"] == 5


def test_generator_input_errors(tmp_path):
    with pytest.raises(ConfigError, match="regime='medium'"):
        generate_registration_set(tmp_path, n_pairs=2, regime="medium")
    with pytest.raises(ConfigError, match="n_pairs=0"):
        generate_registration_set(tmp_path, n_pairs=0)
    with pytest.raises(ConfigError, match="sensor='kinect'"):
        generate_sampling_set(tmp_path, n_sets=2, sensor="kinect")
    with pytest.raises(ConfigError, match="target_views"):
        generate_sampling_set(tmp_path, n_sets=2, target_views="half")
