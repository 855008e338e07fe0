"""The cloud-frame rule (dsmnet_ros.pipeline.frames), shared by the node and refine-bag."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dsmnet_ros.config import RefinerConfig, config_from_dict
from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import invert, make_T
from dsmnet_ros.pipeline.frames import (
    CloudFrame,
    CloudFramePolicy,
    FrameDrop,
    FrameLookupError,
    StaticTransforms,
    parse_xyz_rpy,
)


def _T(xyz, rpy) -> np.ndarray:
    return make_T(Rotation.from_euler("xyz", rpy).as_matrix(), np.asarray(xyz, dtype=np.float64))


def _frames(**kw) -> SimpleNamespace:
    base = {"odom_frame": "odom", "cloud_frame": "auto", "cloud_extrinsic": ""}
    base.update(kw)
    return SimpleNamespace(**base)


T_BASE_MOUNT = _T([0.2, 0.0, 1.1], [0.0, 0.05, 0.0])
T_MOUNT_VELO = _T([0.0, 0.1, 0.2], [0.0, 0.0, 1.2])


def _statics() -> StaticTransforms:
    statics = StaticTransforms()
    statics.set("base_link", "mount", T_BASE_MOUNT)
    statics.set("mount", "velodyne", T_MOUNT_VELO)
    statics.set("base_link", "imu", _T([0.0, 0.0, 0.3], [0.0, 0.0, 0.0]))
    return statics


def test_static_chain_is_composed_both_ways():
    statics = _statics()
    T = statics.lookup("base_link", "velodyne")
    np.testing.assert_allclose(T, T_BASE_MOUNT @ T_MOUNT_VELO, atol=1e-12)
    np.testing.assert_allclose(statics.lookup("velodyne", "base_link"), invert(T), atol=1e-12)
    # through the common parent: imu <- base_link -> mount -> velodyne
    np.testing.assert_allclose(statics.lookup("imu", "velodyne"),
                               invert(statics.lookup("base_link", "imu")) @ T, atol=1e-12)


def test_missing_link_is_named():
    statics = _statics()
    statics.set("lidar_rack", "ouster", np.eye(4))
    with pytest.raises(FrameLookupError, match=r"'lidar_rack'.*'base_link'.*publish base_link -> lidar_rack"):
        statics.lookup("base_link", "ouster")
    with pytest.raises(FrameLookupError, match="nothing was received on /tf_static"):
        StaticTransforms().lookup("base_link", "velodyne")


def test_parse_xyz_rpy_matches_tf2_setrpy_and_rejects_garbage():
    T = parse_xyz_rpy("1, 2, 3, 0.1 0.2 0.3")
    roll, pitch, yaw = 0.1, 0.2, 0.3
    Rx = Rotation.from_rotvec([roll, 0, 0]).as_matrix()
    Ry = Rotation.from_rotvec([0, pitch, 0]).as_matrix()
    Rz = Rotation.from_rotvec([0, 0, yaw]).as_matrix()
    np.testing.assert_allclose(T[:3, :3], Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    assert parse_xyz_rpy("  ") is None
    for bad in ("1 2 3", "a b c d e f", "1 2 3 4 5 nan"):
        with pytest.raises(ConfigError, match="frames.cloud_extrinsic"):
            parse_xyz_rpy(bad)
    with pytest.raises(ConfigError, match="frames.cloud_extrinsic"):
        config_from_dict({"frames": {"cloud_extrinsic": "1 2"}})
    assert config_from_dict({"frames": {"cloud_extrinsic": "0 0 1 0 0 0"}}).frames.cloud_extrinsic


def test_auto_rule_sensor_odom_extrinsic_and_drop():
    policy = CloudFramePolicy(_frames(), statics=_statics())
    assert policy.observe_odometry("odom", "base_link") == []
    same = policy.decide("base_link")
    assert same == CloudFrame("sensor", None, "same")
    assert policy.decide("odom").frame == "odom"
    velo = policy.decide("velodyne")
    assert velo.frame == "sensor" and velo.via == "tf_static"
    np.testing.assert_allclose(velo.T_target_cloud, T_BASE_MOUNT @ T_MOUNT_VELO, atol=1e-12)
    points = np.array([[1.0, 2.0, 3.0]], dtype=np.float32)
    moved = velo.apply(points)
    assert moved.dtype == np.float32
    np.testing.assert_allclose(moved[0], (T_BASE_MOUNT @ T_MOUNT_VELO @ [1, 2, 3, 1])[:3], atol=1e-5)
    dropped = policy.decide("map")
    assert isinstance(dropped, FrameDrop) and dropped.reason == "frame"
    assert "'map'" in dropped.message and "'base_link'" in dropped.message
    notes = policy.drain_notes()
    assert len(notes) == 1 and "velodyne" in notes[0] and "/tf_static" in notes[0]
    policy.decide("velodyne")
    assert policy.drain_notes() == []  # a mismatch is reported once


def test_auto_waits_for_the_first_odometry_fast_lio_camera_init():
    policy = CloudFramePolicy(_frames(), max_waiting=3)
    assert policy.submit("camera_init", "c1") == []
    assert policy.submit("camera_init", "c2") == []
    assert policy.waiting == 2
    released = policy.observe_odometry("camera_init", "body")
    assert [r.payload for r in released] == ["c1", "c2"]
    assert all(r.decision.frame == "odom" for r in released)
    assert policy.submit("body", "c3")[0].decision.frame == "sensor"
    assert any("frames.odom_frame:=camera_init" in n for n in policy.drain_notes())


def test_waiting_is_bounded_and_counted():
    policy = CloudFramePolicy(_frames(), max_waiting=2)
    out = [policy.submit("velodyne", i) for i in range(4)]
    assert out[0] == out[1] == []
    assert [r.payload for r in out[2] + out[3]] == [0, 1]
    assert all(r.decision.reason == "pending_overflow" for r in out[2] + out[3])
    # configured odometry frame needs no wait
    assert policy.submit("odom", "x")[0].decision.frame == "odom"


def test_manual_extrinsic_wins_and_forced_modes_warn_once():
    T = parse_xyz_rpy("0 0 1 0 0 0.5")
    policy = CloudFramePolicy(_frames(cloud_extrinsic="0 0 1 0 0 0.5"), statics=_statics())
    policy.observe_odometry("odom", "base_link")
    d = policy.decide("velodyne")
    assert d.via == "parameter"
    np.testing.assert_allclose(d.T_target_cloud, T)
    forced = CloudFramePolicy(_frames(cloud_frame="sensor"))
    assert forced.submit("velodyne", 1)[0].decision == CloudFrame("sensor", None, "forced")  # no wait
    forced.observe_odometry("odom", "base_link")
    forced.decide("velodyne")
    forced.decide("velodyne")
    assert len(forced.drain_notes()) == 1


def test_policy_accepts_the_real_config_section():
    policy = CloudFramePolicy(RefinerConfig().frames)
    policy.observe_odometry("odom", "lidar")
    assert policy.decide("lidar").frame == "sensor"
