"""Odometry runners (ICP / GICP / KISS-ICP) on simulated frames, and the gt+drift model."""
from __future__ import annotations

import numpy as np
import pytest

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import exp_se3, invert, pose_error
from dsmnet_ros.odometry import DriftModel, auto_config, drift_poses, run_odometry
from dsmnet_ros.sim.capture import simulate_hpmb, simulate_vehicle


@pytest.fixture(scope="module")
def street():
    return simulate_vehicle(sensor="vlp16", n_frames=30, seed=3, gt_max_views=1)  # ~10 m from rest


@pytest.fixture(scope="module")
def turntable():
    return simulate_hpmb("chair", n_groups=3, seed=1)


def _errors(poses, gt):
    return np.array([pose_error(a, b) for a, b in zip(poses, gt)])  # (K, 2): degrees, metres


def test_gicp_tracks_a_street_drive(street):
    poses = run_odometry(street.frames_xyz(), street.stamps_ns, "gicp", initial=street.T_world_sensor_gt[0])
    assert poses.shape == (30, 4, 4)
    assert np.allclose(poses[0], street.T_world_sensor_gt[0])
    errors = _errors(poses, street.T_world_sensor_gt)
    travelled = np.linalg.norm(street.T_world_sensor_gt[-1, :3, 3] - street.T_world_sensor_gt[0, :3, 3])
    assert travelled > 7.0
    assert errors[:, 1].max() < 0.1 and errors[:, 0].max() < 1.5  # metres, degrees over 10 m
    # rigid outputs: orthonormal rotations, exact last row
    R = poses[:, :3, :3]
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-9)
    assert np.allclose(poses[:, 3], [0, 0, 0, 1])


@pytest.mark.parametrize("method", ["icp", "gicp", "kiss"])
def test_odometry_beats_the_no_motion_prior_on_the_turntable(turntable, method):
    gt = turntable.T_world_sensor_gt
    poses = run_odometry(turntable.frames_xyz(), turntable.stamps_ns, method, initial=gt[0])
    assert np.all(np.isfinite(poses))
    errors = _errors(poses, gt)
    no_motion = _errors(np.repeat(gt[:1], len(gt), axis=0), gt)
    # 15 frames: the object turns 70 deg; sparse VLP-16 odometry errs by a few degrees (HPMB-like)
    assert errors[-1, 0] < 0.25 * no_motion[-1, 0]
    assert errors[:, 1].mean() < 0.5 * no_motion[:, 1].mean()


def test_run_odometry_world_frame_follows_initial(turntable):
    frames = turntable.frames_xyz()[:4]
    offset = exp_se3(np.array([0.1, -0.2, 0.3, 1.0, 2.0, -3.0]))
    a = run_odometry(frames, turntable.stamps_ns[:4], "kiss")
    b = run_odometry(frames, turntable.stamps_ns[:4], "kiss", initial=offset)
    assert np.allclose(a[0], np.eye(4))
    assert np.allclose(b, offset[None] @ a, atol=1e-9)


def test_auto_config_scales_with_the_scene(turntable, street):
    near = auto_config(turntable.frames_xyz())
    far = auto_config(street.frames_xyz())
    assert 0.02 < near.voxel_m < 0.04 and near.max_correspondence_m == pytest.approx(10 * near.voxel_m)
    assert far.voxel_m == 0.25 and far.kiss_voxel_m == 1.0
    assert near.kiss_voxel_m == pytest.approx(0.05, rel=0.2)


def test_run_odometry_input_errors():
    frame = np.random.default_rng(0).normal(size=(100, 3))
    with pytest.raises(ConfigError, match="method='loam'"):
        run_odometry([frame, frame], [0, 1], "loam")
    with pytest.raises(ConfigError, match="2 stamps for 3 frames"):
        run_odometry([frame] * 3, [0, 1], "icp")
    with pytest.raises(ConfigError, match="strictly increasing"):
        run_odometry([frame, frame], [5, 5], "icp")
    with pytest.raises(ConfigError, match="empty"):
        run_odometry([], [], "icp")
    with pytest.raises(ConfigError, match="frame 1"):
        run_odometry([frame, frame[:, :2]], [0, 1], "icp")


def _straight_drive(n: int = 200, step_m: float = 0.5) -> np.ndarray:
    return np.stack([exp_se3(np.array([0, 0, 0.002 * k, step_m * k, 0, 0])) for k in range(n)])


def test_drift_model_is_seeded_and_grows_with_distance():
    gt = _straight_drive()
    a = drift_poses(gt, seed=1)
    b = drift_poses(gt, seed=1)
    c = drift_poses(gt, seed=2)
    assert np.array_equal(a, b) and not np.allclose(a, c)
    assert np.allclose(a[0], gt[0])
    error = np.linalg.norm(a[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert error[-1] > 0.05 and error[:20].mean() < error[-20:].mean()
    # no noise: exactly the ground truth (up to composing the true increments)
    quiet = DriftModel(0.0, 0.0, 0.0, 0.0, 0.0)
    assert np.allclose(drift_poses(gt, seed=1, model=quiet), gt, atol=1e-9)
    # per-step increments keep their length to within the modelled noise
    steps = np.linalg.norm((invert(a[:-1]) @ a[1:])[:, :3, 3], axis=1)
    assert np.allclose(steps, 0.5, atol=0.05)


def test_drift_model_errors():
    with pytest.raises(ConfigError, match="rotation_sigma_deg=-1"):
        DriftModel(rotation_sigma_deg=-1)
    with pytest.raises(ConfigError, match=r"\(K, 4, 4\)"):
        drift_poses(np.eye(4), seed=0)
