"""Captures: HPMB and vehicle simulation, determinism, and the bag + side files read back
with rosbags and with mcap (mcap-ros2-support)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import T_from_xyz_quat, invert
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum
from dsmnet_ros.sim.bagout import write_capture
from dsmnet_ros.sim.capture import START_STAMP_NS, simulate_hpmb, simulate_vehicle
from dsmnet_ros.sim.trajectories import rot_z
from msgs_adapters import XYZIRT_DTYPE


@pytest.fixture(scope="module")
def small_capture():
    return simulate_hpmb("chair", sensor="vlp16", seed=2, n_groups=2, odometry="gt+drift")


def _pose_of(odometry_msg) -> np.ndarray:
    p, q = odometry_msg.pose.pose.position, odometry_msg.pose.pose.orientation
    return T_from_xyz_quat(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


def test_hpmb_capture_layout(small_capture):
    cap = small_capture
    assert cap.n_frames == 10
    assert np.array_equal(np.diff(cap.stamps_ns), np.full(9, 100_000_000))  # 10 Hz
    assert cap.stamps_ns[0] == START_STAMP_NS and cap.stamps_ns.dtype == np.int64
    assert all(p.dtype == XYZIRT_DTYPE and len(p) > 50 for p in cap.points)
    assert cap.T_world_sensor_gt.shape == cap.T_world_sensor_odom.shape == (10, 4, 4)
    assert np.allclose(cap.T_world_sensor_odom[0], cap.T_world_sensor_gt[0])
    assert not np.allclose(cap.T_world_sensor_odom[-1], cap.T_world_sensor_gt[-1])  # drift accumulated
    assert cap.gt_surface.dtype == np.float32 and cap.gt_surface.shape[1] == 3
    assert len(cap.gt_surface) > 20 * max(len(p) for p in cap.points)  # dense
    # the frames, placed with the true poses, lie on the gt surface up to the VLP-16 noise
    from scipy.spatial import cKDTree

    distance = cKDTree(cap.gt_surface).query(cap.map_points(cap.T_world_sensor_gt))[0]
    assert np.median(distance) < 0.035 and np.percentile(distance, 10) < 0.01
    meta = cap.metadata
    assert meta["object"] == "chair" and meta["seed"] == 2 and meta["sensor"]["name"] == "vlp16"
    assert meta["n_frames"] == 10 and meta["noise"]["range_sigma_m"] == 0.03
    assert meta["odometry"]["source"] == "gt+drift" and "drift_model" in meta["odometry"]
    # the turntable: undoing frame k's turn puts every sensor on the rail, 2 m from the axis
    lab = np.stack([rot_z(a) @ T for a, T in zip(meta["protocol"]["turn_deg"], cap.T_world_sensor_gt)])
    assert np.allclose(lab[:, 0, 3], -2.0)


def test_capture_is_deterministic_under_a_seed():
    a = simulate_hpmb("quadruped", seed=5, n_groups=2)
    b = simulate_hpmb("quadruped", seed=5, n_groups=2)
    c = simulate_hpmb("quadruped", seed=6, n_groups=2)
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a.points, b.points))
    assert np.array_equal(a.gt_surface, b.gt_surface)
    assert np.array_equal(a.T_world_sensor_gt, b.T_world_sensor_gt)
    assert any(len(x) != len(y) or x.tobytes() != y.tobytes() for x, y in zip(a.points, c.points))
    # the odometry source does not change the frames (separate random streams)
    d = simulate_hpmb("quadruped", seed=5, n_groups=2, odometry="gt+drift")
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a.points, d.points))


def _check_side_files(paths, cap):
    stamps, poses = read_tum(paths["gt_tum"])
    assert np.array_equal(stamps, cap.stamps_ns)
    assert np.allclose(poses, cap.T_world_sensor_gt, atol=1e-8)
    stamps, poses = read_tum(paths["odom_tum"])
    assert np.allclose(poses, cap.T_world_sensor_odom, atol=1e-8)
    assert np.array_equal(read_ply(paths["gt_surface"])["points"], cap.gt_surface)
    meta = json.loads(paths["meta"].read_text())
    assert meta["n_frames"] == cap.n_frames and meta["object"] == cap.metadata["object"]
    assert meta["bag"]["topics"]["/gt/odom"]["frame_id"] == "map"
    assert meta["files"]["gt_surface"] == paths["gt_surface"].name


def _check_rosbags(bag_dir_or_file, cap):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([bag_dir_or_file], default_typestore=typestore) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {"/points": "sensor_msgs/msg/PointCloud2", "/odom": "nav_msgs/msg/Odometry",
                          "/gt/odom": "nav_msgs/msg/Odometry"}
        clouds, gt, odom = [], [], []
        for connection, timestamp, rawdata in reader.messages():
            msg = reader.deserialize(rawdata, connection.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp == timestamp  # record time = header stamp
            if connection.topic == "/points":
                assert msg.header.frame_id == "lidar" and msg.point_step == XYZIRT_DTYPE.itemsize
                assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "ring", "time"]
                clouds.append((stamp, np.frombuffer(bytes(msg.data), dtype=XYZIRT_DTYPE)))
            elif connection.topic == "/gt/odom":
                assert (msg.header.frame_id, msg.child_frame_id) == ("map", "lidar")
                gt.append((stamp, _pose_of(msg)))
            else:
                assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "lidar")
                odom.append((stamp, _pose_of(msg)))
    for k, (stamp, points) in enumerate(sorted(clouds, key=lambda x: x[0])):
        assert stamp == cap.stamps_ns[k] and points.tobytes() == cap.points[k].tobytes()
    gt_poses = np.stack([T for _, T in sorted(gt, key=lambda x: x[0])])
    # ground-truth poses round-trip through the bag (float64 position, unit quaternion)
    errors = np.abs(invert(gt_poses) @ cap.T_world_sensor_gt - np.eye(4))
    assert errors.max() < 1e-9
    assert np.allclose(np.stack([T for _, T in sorted(odom, key=lambda x: x[0])]), cap.T_world_sensor_odom, atol=1e-9)


def _check_mcap(mcap_file, cap):
    gt = []
    n_points = 0
    with open(mcap_file, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            if channel.topic == "/gt/odom":
                gt.append(_pose_of(decoded))
            elif channel.topic == "/points":
                assert schema.name == "sensor_msgs/msg/PointCloud2"
                n_points += decoded.width * decoded.height
    assert np.allclose(np.stack(gt), cap.T_world_sensor_gt, atol=1e-9)
    assert n_points == sum(len(p) for p in cap.points)


def test_single_mcap_file_reads_back_with_rosbags_and_mcap(tmp_path, small_capture):
    paths = write_capture(small_capture, tmp_path / "capture.mcap")
    assert paths["bag"].is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "capture.mcap", "capture_gt.tum", "capture_gt_surface.ply", "capture_meta.json", "capture_odom.tum"]
    from dsmnet_ros.io.bags import open_bag

    with open_bag(paths["bag"]) as bag:  # the project's reader (rosbags AnyReader underneath)
        assert {t: s.count for t, s in bag.topics.items()} == {"/points": 10, "/odom": 10, "/gt/odom": 10}
    _check_mcap(paths["bag"], small_capture)
    _check_side_files(paths, small_capture)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_rosbag2_directory_reads_back(tmp_path, small_capture, storage):
    paths = write_capture(small_capture, tmp_path / "capture", storage=storage)
    assert (paths["bag"] / "metadata.yaml").is_file()
    _check_rosbags(paths["bag"], small_capture)
    _check_side_files(paths, small_capture)
    if storage == "mcap":
        (mcap_file,) = paths["bag"].glob("*.mcap")
        _check_mcap(mcap_file, small_capture)
    with pytest.raises(Exception, match="exists"):
        write_capture(small_capture, tmp_path / "capture", storage=storage)


def test_write_capture_rejects_mismatched_storage(tmp_path, small_capture):
    with pytest.raises(ConfigError, match="storage"):
        write_capture(small_capture, tmp_path / "x.mcap", storage="sqlite3")
    with pytest.raises(ConfigError, match="storage"):
        write_capture(small_capture, tmp_path / "x", storage="rosbag1")


def test_vehicle_capture():
    cap = simulate_vehicle(sensor="vlp16", n_frames=4, seed=1, gt_max_views=2)
    assert cap.n_frames == 4 and cap.metadata["kind"] == "vehicle"
    assert min(len(p) for p in cap.points) > 10_000  # street scale: most rays return
    steps = np.linalg.norm(np.diff(cap.T_world_sensor_gt[:, :2, 3], axis=0), axis=1)
    # from rest at 2.5 m/s^2, 10 Hz: 1.25 cm, then 3.75 cm, 6.25 cm (a = 2.5 m/s^2 * 0.01 s^2 per step)
    assert steps == pytest.approx([0.0125, 0.0375, 0.0625], rel=0.05)
    long_drive = simulate_vehicle(sensor="vlp16", n_frames=40, seed=1, gt_max_views=1, odometry="gt")
    cruise = np.linalg.norm(np.diff(long_drive.T_world_sensor_gt[-5:, :2, 3], axis=0), axis=1)
    assert cruise == pytest.approx([0.8] * 4, rel=0.02)  # 8 m/s at 10 Hz once at speed
    scene = cap.metadata["scene"]
    assert scene["buildings"] > 0 and scene["cars"] > 0 and scene["trees"] + scene["poles"] > 0


def test_input_failures_jump_once_or_stall_and_go_on():
    from dsmnet_ros.geometry.se3 import exp_se3
    from dsmnet_ros.sim.capture import JUMP, STALL_FRAMES, input_failure

    gt = np.array([exp_se3(np.array([0.0, 0.0, 0.01 * k, 0.8 * k, 0.0, 0.0])) for k in range(60)])
    jumped = input_failure(gt, gt, "gt+jump")
    np.testing.assert_allclose(jumped[:30], gt[:30])
    np.testing.assert_allclose(jumped[30:], exp_se3(np.array(JUMP)) @ gt[30:], atol=1e-12)
    stalled = input_failure(gt, gt, "gt+stall")
    np.testing.assert_allclose(stalled[20:20 + STALL_FRAMES], np.repeat(gt[20:21], STALL_FRAMES, axis=0))
    # after the stall the motion goes on from where it stopped: the steps are the truth's again
    steps = np.einsum("nij,njk->nik", np.linalg.inv(stalled[35:-1]), stalled[36:])
    np.testing.assert_allclose(steps, np.einsum("nij,njk->nik", np.linalg.inv(gt[35:-1]), gt[36:]), atol=1e-9)
    assert np.linalg.norm(stalled[-1, :3, 3] - gt[-1, :3, 3]) > 10.0  # 15 frames x 0.8 m of motion lost
    cap = simulate_vehicle(sensor="vlp16", n_frames=6, seed=1, gt_max_views=1, odometry="gt+jump")
    assert cap.metadata["odometry"]["source"] == "gt+jump"
    with pytest.raises(ConfigError, match="unknown"):
        input_failure(gt, gt, "gt+spin")


def test_simulator_input_errors():
    with pytest.raises(ConfigError, match="odometry='slam'"):
        simulate_hpmb(n_groups=1, odometry="slam")
    with pytest.raises(ConfigError, match="n_groups=0"):
        simulate_hpmb(n_groups=0)
    with pytest.raises(ConfigError, match="distance_m"):
        simulate_hpmb("sofa", distance_m=0.3)
    with pytest.raises(ConfigError, match="n_frames=1"):
        simulate_vehicle(n_frames=1)


def _deskewed(points, T_start, T_end, period_s=0.1):
    from scipy.spatial.transform import Rotation, Slerp

    fraction = points["time"].astype(np.float64) / period_s
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_start[:3, :3], T_end[:3, :3]])))
    xyz = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)
    origins = T_start[:3, 3] + fraction[:, None] * (T_end[:3, 3] - T_start[:3, 3])
    return np.einsum("rij,rj->ri", slerp(fraction).as_matrix(), xyz) + origins


def test_motion_distortion_is_undone_by_deskewing_with_the_time_field():
    from scipy.spatial import cKDTree

    from dsmnet_ros.geometry.se3 import transform_points

    results = {}
    for distorted in (False, True):
        cap = simulate_vehicle(sensor="vlp16", n_frames=30, seed=2, gt_max_views=3, motion_distortion=distorted)
        assert cap.metadata["trajectory"]["motion_distortion"] is distorted
        k = 28  # about 7 m/s: 0.7 m of travel during the revolution
        T0, T1 = cap.T_world_sensor_gt[k], cap.T_world_sensor_gt[k + 1]
        tree = cKDTree(cap.gt_surface)
        raw = np.percentile(tree.query(transform_points(T0, cap.frames_xyz()[k]))[0], 75)
        deskewed = np.percentile(tree.query(_deskewed(cap.points[k], T0, T1))[0], 75)
        results[distorted] = (raw, deskewed)
    assert results[False][0] < results[False][1]  # static frames: deskewing would distort them
    assert results[True][1] < results[True][0]  # moving sensor: deskewing puts points back on the surface
    assert results[True][1] == pytest.approx(results[False][0], rel=0.15)
