"""The inference API and the dsmnet backend on a tiny untrained model, plus the shipped weights
on a simulated held-out pair."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.geometry.se3 import invert, pose_error
from dsmnet_ros.model.config import tiny_config
from dsmnet_ros.model.inference import DSMNetInference, RefineInputError
from dsmnet_ros.model.network import DSMNet
from dsmnet_ros.model.weights import SHIPPED_WEIGHTS, load_weights, save_weights
from dsmnet_ros.pipeline.backend import Window, make_backend

torch.set_num_threads(1)


def _box_surface(rng: np.random.Generator, n: int, size=(1.0, 0.6, 0.8)) -> np.ndarray:
    """n points on the surface of a box centred at the origin (object frame)."""
    pts = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = rng.integers(0, 3, n)
    sign = rng.choice([-0.5, 0.5], n)
    pts[np.arange(n), face] = sign * np.asarray(size)[face]
    return pts


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_weights(DSMNet(tiny_config()), path, {"note": "untrained test model"})
    return path


def _window(rng, K=3, n=300, offset=None):
    poses = np.repeat(np.eye(4)[None], K, 0)
    poses[:, 0, 3] = np.arange(K) * 0.05 + (offset if offset is not None else 0.0)
    surface = _box_surface(rng, 4000) + [offset if offset is not None else 0.0, 0.0, 0.0]
    points_sensor = []
    for k in range(K):
        world = surface[rng.choice(len(surface), n, replace=False)] + rng.normal(0, 0.005, (n, 3))
        points_sensor.append((world @ invert(poses[k])[:3, :3].T + invert(poses[k])[:3, 3]).astype(np.float32))
    return points_sensor, poses


def test_weights_round_trip_is_exact_and_weights_only(tiny_weights):
    model, meta = load_weights(tiny_weights)
    assert meta["note"] == "untrained test model"
    again = torch.load(tiny_weights, map_location="cpu", weights_only=True)
    for k, v in model.state_dict().items():
        assert torch.equal(v, again["state_dict"][k])


def test_refine_shapes_anchor_and_determinism(tiny_weights):
    rng = np.random.default_rng(1)
    points, poses = _window(rng, offset=1000.0)  # far from the origin: the window-local frame matters
    model = DSMNetInference.from_weights(tiny_weights, iterations=2, num_threads=1)
    out = model.refine(points, poses, n_fixed=1, n_output=100)
    assert out.T_world_sensor.shape == (3, 4, 4) and out.T_world_sensor.dtype == np.float64
    np.testing.assert_array_equal(out.T_world_sensor[0], poses[0])
    assert out.points_world.shape == (100, 3) and out.points_world.dtype == np.float32
    assert out.confidence.shape == (100,) and 0 <= out.confidence.min() and out.confidence.max() <= 1
    assert set(out.maps) == {"R", "D", "S", "frame"} and len(out.maps["R"]) == 900
    assert np.array_equal(np.bincount(out.maps["frame"]), [300, 300, 300])
    # the refined surface lies on the window's box (within the box half-size + offset bound)
    local = out.points_world.astype(np.float64) - [1000.0, 0.0, 0.0]
    assert np.all(np.abs(local) < 0.5 + 0.1 + 0.05)
    # corrections stay rigid and small for an already consistent window
    for k in range(3):
        R = out.T_world_sensor[k, :3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert {"pcr", "pcs", "maps", "total"} <= set(out.timings_s)
    again = model.refine(points, poses, n_fixed=1, n_output=100)
    np.testing.assert_array_equal(again.T_world_sensor, out.T_world_sensor)
    np.testing.assert_array_equal(again.points_world, out.points_world)


def test_vehicle_scale_window_is_patched(tiny_weights):
    rng = np.random.default_rng(2)
    ground = np.column_stack([rng.uniform(-20, 20, 3000), rng.uniform(-20, 20, 3000), rng.normal(0, 0.02, 3000)])
    poses = np.repeat(np.eye(4)[None], 2, 0)
    model = DSMNetInference.from_weights(tiny_weights, iterations=1, patch_extent_m=8.0)
    out = model.refine([ground[:1500].astype(np.float32), ground[1500:].astype(np.float32)], poses,
                       n_fixed=1, n_output=2000)
    # several patches merged: output spans the whole ground, roughly the asked size, no duplicates
    assert np.ptp(out.points_world[:, 0]) > 30 and np.ptp(out.points_world[:, 1]) > 30
    assert 1000 <= len(out.points_world) <= 4000
    assert np.abs(out.points_world[:, 2]).max() < 0.5


def test_refine_rejects_bad_input(tiny_weights):
    model = DSMNetInference.from_weights(tiny_weights)
    good = np.zeros((10, 3), np.float32) + np.arange(10)[:, None]
    with pytest.raises(RefineInputError, match="T_world_sensor"):
        model.refine([good, good], np.eye(4)[None])
    with pytest.raises(RefineInputError, match=r"points_sensor\[1\]"):
        model.refine([good, np.zeros((5, 2), np.float32)], np.repeat(np.eye(4)[None], 2, 0))
    with pytest.raises(RefineInputError, match="n_fixed"):
        model.refine([good], np.eye(4)[None], n_fixed=3)
    with pytest.raises(DsmnetError, match="device"):
        DSMNetInference.from_weights(tiny_weights, device="tpu")
    with pytest.raises(DsmnetError, match="does not exist"):
        DSMNetInference.from_weights("/nonexistent/w.pt")


def test_backend_wraps_inference(tiny_weights):
    rng = np.random.default_rng(3)
    points, poses = _window(rng)
    backend = make_backend("dsmnet", {"weights": str(tiny_weights), "iterations": 1, "n_output": 64})
    window = Window(stamps_ns=np.arange(3, dtype=np.int64) * 10**8, points_sensor=points, T_world_sensor=poses,
                    n_fixed=1)
    result = backend.refine(window)
    direct = DSMNetInference.from_weights(tiny_weights, iterations=1, num_threads=1).refine(
        points, poses, n_fixed=1, n_output=64)
    np.testing.assert_allclose(result.T_world_sensor, direct.T_world_sensor, atol=1e-12)
    assert result.points_world.shape == (64, 3) and "maps" in result.info
    with pytest.raises(DsmnetError, match="iterations"):
        make_backend("dsmnet", {"iterations": 0})


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="shipped weights missing")
def test_shipped_weights_reduce_pose_error_on_held_out_pairs(tmp_path):
    """Held-out (EVAL_SEEDS) VLP-16 pairs, each source moved by a further 4 deg / 0.15 m: the
    shipped model must remove most of the translation error and not worsen the rotation."""
    from dsmnet_ros.model.data import RegistrationData
    from dsmnet_ros.sim.datasets import generate_registration_set
    from dsmnet_ros.sim.splits import EVAL_SEEDS

    generate_registration_set(tmp_path, n_pairs=4, regime="small", seeds=EVAL_SEEDS, rng_seed=7)
    data = RegistrationData.load(tmp_path)
    model = DSMNetInference.from_weights(iterations=2, num_threads=1)
    rng = np.random.default_rng(0)
    before, after = [], []
    for i in range(len(data)):
        src, tgt = np.unique(data.source[i], axis=0), np.unique(data.target[i], axis=0)
        axis = rng.normal(size=3)
        direction = rng.normal(size=3)
        P = np.eye(4)
        P[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(4.0)).as_matrix()
        P[:3, 3] = direction / np.linalg.norm(direction) * 0.15
        moved = src @ invert(P)[:3, :3].T + invert(P)[:3, 3]  # T_target_moved = T_gt @ P
        T_gt = data.T_target_source[i] @ P
        out = model.refine([tgt, moved.astype(np.float32)], np.repeat(np.eye(4)[None], 2, 0), n_fixed=1)
        before.append(pose_error(np.eye(4), T_gt))
        after.append(pose_error(out.T_world_sensor[1], T_gt))
    before, after = np.array(before), np.array(after)
    assert np.median(after[:, 1]) < 0.4 * np.median(before[:, 1])
    assert np.median(after[:, 0]) < np.median(before[:, 0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_refine_agrees_with_cpu(tiny_weights):
    rng = np.random.default_rng(5)
    points, poses = _window(rng)
    cpu = DSMNetInference.from_weights(tiny_weights, device="cpu", iterations=1).refine(points, poses, n_fixed=1)
    gpu = DSMNetInference.from_weights(tiny_weights, device="cuda", iterations=1).refine(points, poses, n_fixed=1)
    for k in range(len(points)):
        E_R, E_t = pose_error(gpu.T_world_sensor[k], cpu.T_world_sensor[k])
        assert E_R < 0.5 and E_t < 0.01
    assert gpu.points_world.shape == cpu.points_world.shape
