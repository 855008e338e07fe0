"""The factor-graph scenario scenes: a corridor with a weak direction, a street loop that returns
to its start, and the 'gt+noise' odometry source (white, non-accumulating pose noise)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import invert, pose_error, transform_points
from dsmnet_ros.io.bags import open_bag
from dsmnet_ros.odometry.drift import DriftModel, PoseNoiseModel, drift_poses, noisy_poses
from dsmnet_ros.sim.capture import ODOMETRY_SOURCES, simulate_corridor, simulate_loop
from dsmnet_ros.sim.scenes import make_corridor_scene
from dsmnet_ros.sim.trajectories import corridor_poses
from dsmnet_ros.tools.cli import main


@pytest.fixture(scope="module")
def corridor():
    return simulate_corridor(seed=1, n_frames=30, gt_max_views=3, odometry="gt+noise")


@pytest.fixture(scope="module")
def loop():
    # the default drive (200 frames at 7 m/s), with a thin ground-truth surface to stay fast
    return simulate_loop(seed=0, gt_max_views=2)


def test_corridor_is_long_and_narrow_with_both_walls_in_every_frame(corridor):
    meta = corridor.metadata
    assert meta["kind"] == "corridor" and meta["sensor"]["name"] == "vlp16" and meta["n_frames"] == 30
    lo, hi = corridor.gt_surface.min(axis=0), corridor.gt_surface.max(axis=0)
    extent = hi - lo
    assert extent[0] > 40.0 and extent[1] < 3.5 and extent[2] < 3.5
    assert extent[0] / extent[1] > 12.0
    half_width = meta["scene"]["width_m"] / 2
    for k in (0, 15, 29):
        points_world = transform_points(corridor.T_world_sensor_gt[k], corridor.frames_xyz()[k])
        wall_band = (points_world[:, 2] > 0.3) & (points_world[:, 2] < 2.7)
        for side in (-1, 1):
            on_wall = wall_band & (np.abs(points_world[:, 1] - side * half_width) < 0.1)
            assert on_wall.sum() > 1000, (k, side)
        assert 15_000 < len(points_world) < 30_000
    # walking speed along +x, the sideways wobble small
    positions = corridor.T_world_sensor_gt[:, :3, 3]
    assert 1.0 < positions[-1, 0] - positions[0, 0] < 3.0
    assert np.abs(positions[:, 1]).max() < 0.15 and np.abs(positions[:, 1]).max() > 0.005


def test_corridor_is_four_planes_but_for_a_few_door_recesses(corridor):
    meta = corridor.metadata["scene"]
    surface = corridor.gt_surface.astype(np.float64)
    off_planes = ((np.abs(np.abs(surface[:, 1]) - meta["width_m"] / 2) > 0.05) & (np.abs(surface[:, 2]) > 0.05)
                  & (np.abs(surface[:, 2] - meta["height_m"]) > 0.05))
    # the recesses are the only surface off the floor, the ceiling and the two walls
    assert 0 < off_planes.mean() < 0.03
    recessed = np.abs(surface[off_planes, 1]) > meta["width_m"] / 2
    assert recessed.mean() > 0.95
    near_a_door = np.zeros(len(surface), dtype=bool)
    for door in meta["doors"]:
        near_a_door |= np.abs(surface[:, 0] - door["x_m"]) < door["width_m"] / 2 + 0.1
    assert near_a_door[off_planes].all()
    scene = make_corridor_scene(seed=0, length_m=50.0, n_doors=4)
    assert len(scene.doors) == 4 and all(2.0 < d["x_m"] < 48.0 for d in scene.doors)
    assert make_corridor_scene(seed=0).doors == scene.doors
    assert make_corridor_scene(seed=1).doors != scene.doors


def test_corridor_walk_stays_inside_and_is_seeded():
    poses = corridor_poses(n_frames=300, speed_mps=1.0, seed=5)
    assert np.allclose(poses, corridor_poses(n_frames=300, speed_mps=1.0, seed=5))
    assert not np.allclose(poses, corridor_poses(n_frames=300, speed_mps=1.0, seed=6))
    yaw = np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    assert np.abs(yaw).max() < 8.0
    with pytest.raises(ConfigError, match="length_m=20"):
        simulate_corridor(n_frames=300, length_m=20.0)


def test_loop_returns_to_its_start(loop):
    meta = loop.metadata
    assert meta["kind"] == "loop" and meta["n_frames"] == 200
    size_x, size_y = meta["loop"]["size_m"]
    assert 40.0 <= size_x <= 60.0 and 30.0 <= size_y <= 40.0
    assert 15_000 < meta["points_per_frame"]["median"] < 30_000
    first, last = loop.T_world_sensor_gt[0], loop.T_world_sensor_gt[-1]
    r_err, t_err = pose_error(last, first)
    assert t_err < 2.0 and r_err < 5.0
    assert meta["loop"]["end_to_start_m"] == pytest.approx(t_err)
    # it went around the block: far from the start half way, and turned through 360 degrees
    positions = loop.T_world_sensor_gt[:, :3, 3]
    assert np.linalg.norm(positions - positions[0], axis=1).max() > 25.0
    yaw = np.unwrap(np.arctan2(loop.T_world_sensor_gt[:, 1, 0], loop.T_world_sensor_gt[:, 0, 0]))
    assert np.degrees(yaw[-1] - yaw[0]) == pytest.approx(360.0, abs=5.0)
    # the last frames see what the first ones saw
    from scipy.spatial import cKDTree

    first_world = transform_points(first, loop.frames_xyz()[0])
    last_world = transform_points(last, loop.frames_xyz()[-1])
    assert np.median(cKDTree(first_world).query(last_world)[0]) < 0.3


def test_loop_overlap_drives_on_past_the_start_and_short_drives_are_refused():
    with pytest.raises(ConfigError, match="too short for a loop"):
        simulate_loop(n_frames=50, speed_mps=5.0)
    with pytest.raises(ConfigError, match="overlap_m=-1"):
        simulate_loop(overlap_m=-1.0)


def test_gt_noise_is_white_and_does_not_grow():
    # a long synthetic drive, 1 m per frame
    K = 900
    gt = np.tile(np.eye(4), (K, 1, 1))
    gt[:, 0, 3] = np.arange(K, dtype=float)
    model = PoseNoiseModel(translation_sigma_m=0.05, rotation_sigma_deg=0.5)
    noisy = noisy_poses(gt, seed=3, model=model)
    drifted = drift_poses(gt, seed=3, model=DriftModel())
    assert np.array_equal(noisy[0], gt[0])
    assert np.array_equal(noisy, noisy_poses(gt, seed=3, model=model))
    assert not np.allclose(noisy, noisy_poses(gt, seed=4, model=model))
    t_err = np.array([pose_error(n, g)[1] for n, g in zip(noisy, gt)])
    r_err = np.array([pose_error(n, g)[0] for n, g in zip(noisy, gt)])
    # per-axis sigma as configured; bounded (chi with 3 dof: 6 sigma is far out)
    offsets = np.stack([(invert(g) @ n)[:3, 3] for n, g in zip(noisy[1:], gt[1:])])
    assert np.std(offsets, axis=0) == pytest.approx([0.05] * 3, rel=0.1)
    assert t_err.max() < 6 * 0.05 and r_err.max() < 6 * 0.5
    # not growing: the last third is like the first third; gt+drift's error grows
    thirds = np.array_split(np.arange(1, K), 3)
    assert 0.8 < t_err[thirds[2]].mean() / t_err[thirds[0]].mean() < 1.25
    drift_err = np.array([pose_error(d, g)[1] for d, g in zip(drifted, gt)])
    assert drift_err[thirds[2]].mean() > 3 * drift_err[thirds[0]].mean()
    # consecutive errors are independent (white), unlike a random walk
    x = offsets[:, 0]
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 0.15
    with pytest.raises(ConfigError, match="translation_sigma_m=-1"):
        PoseNoiseModel(translation_sigma_m=-1.0)


def test_gt_noise_source_in_a_capture_keeps_the_frames(corridor):
    assert "gt+noise" in ODOMETRY_SOURCES
    meta = corridor.metadata["odometry"]
    assert meta == {"source": "gt+noise", "noise_model": {"translation_sigma_m": 0.05, "rotation_sigma_deg": 0.5}}
    assert np.array_equal(corridor.T_world_sensor_odom[0], corridor.T_world_sensor_gt[0])
    t_err = [pose_error(o, g)[1] for o, g in zip(corridor.T_world_sensor_odom[1:], corridor.T_world_sensor_gt[1:])]
    assert 0.02 < np.median(t_err) < 0.15
    # the odometry source never changes the frames; the noise model's sigmas reach the poses
    quiet = simulate_corridor(seed=1, n_frames=30, gt_max_views=1, odometry="gt+noise",
                              noise=PoseNoiseModel(translation_sigma_m=0.001, rotation_sigma_deg=0.01))
    assert all(np.array_equal(a, b) for a, b in zip(quiet.points, corridor.points))
    assert np.array_equal(quiet.T_world_sensor_gt, corridor.T_world_sensor_gt)
    quiet_err = [pose_error(o, g)[1] for o, g in zip(quiet.T_world_sensor_odom[1:], quiet.T_world_sensor_gt[1:])]
    assert np.median(quiet_err) < 0.005


def test_scenes_are_deterministic_per_seed():
    a = simulate_corridor(seed=7, n_frames=3, gt_max_views=1, odometry="gt+drift")
    b = simulate_corridor(seed=7, n_frames=3, gt_max_views=1, odometry="gt+drift")
    c = simulate_corridor(seed=8, n_frames=3, gt_max_views=1, odometry="gt+drift")
    assert all(np.array_equal(p, q) for p, q in zip(a.points, b.points))
    assert np.array_equal(a.T_world_sensor_odom, b.T_world_sensor_odom)
    assert np.array_equal(a.gt_surface, b.gt_surface)
    assert a.metadata["scene"]["doors"] != c.metadata["scene"]["doors"]
    assert not np.array_equal(a.T_world_sensor_gt, c.T_world_sensor_gt)
    short = dict(n_frames=100, speed_mps=10.0, gt_max_views=1)
    d, e = simulate_loop(seed=2, **short), simulate_loop(seed=2, **short)
    assert all(np.array_equal(p, q) for p, q in zip(d.points[::20], e.points[::20]))
    assert np.array_equal(d.T_world_sensor_gt, e.T_world_sensor_gt)
    f = simulate_loop(seed=3, **short)
    assert f.metadata["scene"] != d.metadata["scene"] or len(f.points[0]) != len(d.points[0])


def test_cli_writes_corridor_and_loop_bags(tmp_path, capsys):
    out = tmp_path / "corridor.mcap"
    assert main(["simulate", "corridor", "--frames", "4", "--odometry", "gt+noise", "--noise-translation-m", "0.1",
                 "--doors", "2", "--seed", "3", "--out", str(out), "--quiet"]) == 0
    assert "4 frames of vlp16" in capsys.readouterr().out
    with open_bag(out) as bag:
        assert {t: s.count for t, s in bag.topics.items()} == {"/points": 4, "/odom": 4, "/gt/odom": 4}
    meta = json.loads((tmp_path / "corridor_meta.json").read_text())
    assert meta["kind"] == "corridor" and meta["seed"] == 3
    assert meta["scene"]["doors"] and len(meta["scene"]["doors"]) == 2
    assert meta["odometry"]["noise_model"]["translation_sigma_m"] == 0.1
    out = tmp_path / "loop.mcap"
    assert main(["simulate", "loop", "--frames", "100", "--speed", "10", "--odometry", "gt+drift",
                 "--out", str(out), "--quiet"]) == 0
    with open_bag(out) as bag:
        assert {t: s.count for t, s in bag.topics.items()} == {"/points": 100, "/odom": 100, "/gt/odom": 100}
    meta = json.loads((tmp_path / "loop_meta.json").read_text())
    assert meta["kind"] == "loop" and meta["loop"]["end_to_start_m"] < 2.0
    for suffix in ("_gt_surface.ply", "_gt.tum", "_odom.tum"):
        assert (tmp_path / f"loop{suffix}").stat().st_size > 0
    assert main(["simulate", "loop", "--frames", "20", "--out", str(tmp_path / "short.mcap"), "--quiet"]) == 2
    assert "too short for a loop" in capsys.readouterr().err
